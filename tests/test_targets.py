"""Hand-computed checks of the target functions (paper Eqs. 18/19, lambda-returns, GAE, return scale).

Shared H = 3, N = 2 example, gamma = 0.5 (exact in binary floating point):

    transition k :      0    1    2
    column 0  r  :      1    2    3        c : 1 1 1        V(s_0..s_3) : 10 20 40  8
    column 1  r  :      1    2    3        c : 1 0 1        V(s_0..s_3) :  0  4  6 -2
                                  ^ the continue of transition 1 is 0 (termination mid-rollout)
"""


import pytest
import torch

from dreamer_sac.agents.targets import (
    ReturnNormalizer,
    gae,
    imagined_nstep_targets,
    imagined_onestep_targets,
    lambda_returns,
    linear_recurrence,
    one_step_target,
    real_nstep_targets,
    rollout_weights,
)

G = 0.5
R = torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
C = torch.tensor([[1.0, 1.0], [1.0, 0.0], [1.0, 1.0]])
V = torch.tensor([[10.0, 0.0], [20.0, 4.0], [40.0, 6.0], [8.0, -2.0]])


def test_one_step_target_eq18():
    r = torch.tensor([1.0, -40.0, 0.5])
    c = torch.tensor([1.0, 0.0, 1.0])
    v = torch.tensor([10.0, 123.0, -2.0])
    # 1 + 0.9*10 = 10 ; -40 + 0 = -40 ; 0.5 + 0.9*(-2) = -1.3
    torch.testing.assert_close(one_step_target(r, c, v, 0.9), torch.tensor([10.0, -40.0, -1.3]))
    with pytest.raises(AssertionError, match="must match"):
        one_step_target(r, c[:2], v, 0.9)


# real n-step example (gamma = 0.5, n = 3), columns t = 0..4 of a T = 6 segment:
#   row 0: one episode through the segment, V(s_{t+1}) = 10 20 30 40 50
#   row 1: r = 1 -40 | 0 | -1 2 : a crash on column 1 (c = 0), row 2 its final observation (no link),
#          a new episode from row 3 whose time-out leaves row 5 as the final observation (c = 1)
RR = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0], [1.0, -40.0, 0.0, -1.0, 2.0]])
RC = torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0], [1.0, 0.0, 1.0, 1.0, 1.0]])
RL = torch.tensor([[True] * 5, [True, True, False, True, True]])
RV = torch.tensor([[10.0, 20.0, 30.0, 40.0, 50.0], [4.0, 99.0, 7.0, 6.0, 8.0]])


def test_real_nstep_hand_computed():
    # row 0: y_0 = 1 + .5*2 + .25*3 + .125*V(s_3)=30          = 6.5
    #        y_1 = 2 + .5*3 + .25*4 + .125*40                 = 9.5
    #        y_2 = 3 + .5*4 + .25*5 + .125*50                 = 12.5
    #        y_3 = 4 + .5*5 + .25*V(s_5)=50   (segment ends)  = 19
    #        y_4 = 5 + .5*50                                  = 30
    # row 1: y_0 = 1 + .5*(-40) + .25*0*V(s_2)  (crash)        = -19
    #        y_1 = -40                                        = -40
    #        y_2 = no transition                              = 0
    #        y_3 = -1 + .5*2 + .25*V(s_5)=8   (time-out)      = 2
    #        y_4 = 2 + .5*8                                   = 6
    y, steps = real_nstep_targets(RR, RC, RL, RV, 0.5, 3)
    torch.testing.assert_close(y, torch.tensor([[6.5, 9.5, 12.5, 19.0, 30.0], [-19.0, -40.0, 0.0, 2.0, 6.0]]))
    assert steps.tolist() == [[3, 3, 3, 2, 1], [2, 1, 0, 2, 1]]


def test_real_nstep_with_n1_is_eq18_and_ignores_values_behind_a_termination():
    y1, steps = real_nstep_targets(RR, RC, RL, RV, 0.5, 1)
    torch.testing.assert_close(y1[RL], one_step_target(RR[RL], RC[RL], RV[RL], 0.5))
    assert steps.tolist() == [[1] * 5, [1, 1, 0, 1, 1]]
    bad = RV.clone()
    bad[1, 1] = float("inf")  # V of the crash's final observation: multiplied by c = 0, never used
    bad[1, 2] = float("nan")  # no transition on that column
    torch.testing.assert_close(real_nstep_targets(RR, RC, RL, bad, 0.5, 3)[0], real_nstep_targets(RR, RC, RL, RV, 0.5, 3)[0])
    # n past the segment: every return runs to the segment's end or to the episode's end
    y9, steps9 = real_nstep_targets(RR, RC, RL, RV, 0.5, 9)
    assert steps9.tolist() == [[5, 4, 3, 2, 1], [2, 1, 0, 2, 1]]
    torch.testing.assert_close(y9[0, 0], torch.tensor(1 + .5 * 2 + .25 * 3 + .125 * 4 + .0625 * 5 + .03125 * 50))


def test_nstep_hand_computed():
    # column 0 (N_k = 3, 2, 1):
    #   y_2 = 3 + .5*8                          = 7
    #   y_1 = 2 + .5*3 + .25*8                  = 5.5
    #   y_0 = 1 + .5*2 + .25*3 + .125*8         = 3.75
    # column 1 (c_1 = 0 cuts everything after transition 1 for y_0 and y_1):
    #   y_2 = 3 + .5*1*(-2)                     = 2
    #   y_1 = 2 + .5*0*(...)                    = 2
    #   y_0 = 1 + .5*1*2 + .25*(1*0)*3 + 0      = 2
    expected = torch.tensor([[3.75, 2.0], [5.5, 2.0], [7.0, 2.0]])
    torch.testing.assert_close(imagined_nstep_targets(R, C, V, G), expected)


def test_nstep_only_bootstraps_from_last_state():
    V2 = V.clone()
    V2[:3] = 1e6  # V(s_0..s_2) must not matter
    torch.testing.assert_close(imagined_nstep_targets(R, C, V2, G), imagined_nstep_targets(R, C, V, G))


def test_onestep_hand_computed():
    # column 0: 1+.5*20=11, 2+.5*40=22, 3+.5*8=7 ; column 1: 1+.5*4=3, 2+0=2, 3+.5*(-2)=2
    expected = torch.tensor([[11.0, 3.0], [22.0, 2.0], [7.0, 2.0]])
    torch.testing.assert_close(imagined_onestep_targets(R, C, V, G), expected)


def test_nstep_equals_onestep_for_h1():
    g = torch.Generator().manual_seed(0)
    r, c, v = torch.randn(1, 7, generator=g), (torch.rand(1, 7, generator=g) > 0.3).float(), torch.randn(2, 7, generator=g)
    torch.testing.assert_close(imagined_nstep_targets(r, c, v, 0.99), imagined_onestep_targets(r, c, v, 0.99))
    torch.testing.assert_close(imagined_nstep_targets(r, c, v, 0.99), one_step_target(r[0], c[0], v[1], 0.99)[None])


def _loop_recurrence(x, beta, boot):
    ys = [boot]
    for k in reversed(range(x.shape[0])):
        ys.append(x[k] + beta[k] * ys[-1])
    return torch.stack(ys[::-1][:-1])


@pytest.mark.parametrize("L,block", [(5, 64), (130, 64), (7, 3), (1, 1)])
def test_linear_recurrence_matches_loop(L, block):
    g = torch.Generator().manual_seed(L)
    x = torch.randn(L, 4, 3, generator=g, dtype=torch.float64)
    beta = torch.rand(L, 4, 3, generator=g, dtype=torch.float64) * (torch.rand(L, 4, 3, generator=g) > 0.2)
    boot = torch.randn(4, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(linear_recurrence(x, beta, boot, block=block), _loop_recurrence(x, beta, boot))


def test_nstep_fractional_continues_and_grad():
    # c = 0.5 everywhere, gamma = 0.5 -> beta = 0.25; r = 1, V(s_2) = 16, H = 2:
    #   y_1 = 1 + .25*16 = 5 ; y_0 = 1 + .25*1 + .0625*16 = 2.25
    r = torch.ones(2, 1, requires_grad=True)
    y = imagined_nstep_targets(r, torch.full((2, 1), 0.5), torch.tensor([[0.0], [0.0], [16.0]]), G)
    torch.testing.assert_close(y, torch.tensor([[2.25], [5.0]]))
    y.sum().backward()
    torch.testing.assert_close(r.grad, torch.tensor([[1.0], [1.25]]))  # d(y0+y1)/dr_1 = .25 + 1


def test_rollout_weights():
    torch.testing.assert_close(rollout_weights(C), torch.tensor([[1.0, 1.0], [1.0, 1.0], [1.0, 0.0]]))


def test_lambda_returns_hand_computed():
    # lam = 0.5, gamma = 0.5 ; R_3 = v_3
    # column 0: R_2 = 3 + .5*(.5*8 + .5*8)        = 7
    #           R_1 = 2 + .5*(.5*40 + .5*7)       = 13.75
    #           R_0 = 1 + .5*(.5*20 + .5*13.75)   = 9.4375
    # column 1: R_2 = 3 + .5*(.5*(-2) + .5*(-2))  = 2
    #           R_1 = 2 + 0                       = 2
    #           R_0 = 1 + .5*(.5*4 + .5*2)        = 2.5
    expected = torch.tensor([[9.4375, 2.5], [13.75, 2.0], [7.0, 2.0]])
    torch.testing.assert_close(lambda_returns(R, C, V, G, 0.5), expected)


def test_lambda_limits():
    torch.testing.assert_close(lambda_returns(R, C, V, G, 1.0), imagined_nstep_targets(R, C, V, G))
    torch.testing.assert_close(lambda_returns(R, C, V, G, 0.0), imagined_onestep_targets(R, C, V, G))


def test_gae_hand_computed():
    # gamma = lam = 0.5 (gamma*lam = 0.25), T = 3, two envs.
    # env 0: step 1 is TRUNCATED (episode_end=1, terminated=0, next_value = V(final obs) = 10).
    #   delta = [1 + .5*6 - 4, 2 + .5*10 - 6, 3 + .5*2 - 8] = [0, 1, -4]
    #   A_2 = -4 ; A_1 = 1 + 0 (cut) = 1 ; A_0 = 0 + .25*1 = 0.25 ; returns = A + V = [4.25, 7, 4]
    # env 1: step 0 is TERMINATED (next_value 999 ignored, recursion cut).
    #   delta = [-40 - 2, 1 + .5*2 - 4, 2 + .5*8 - 2] = [-42, -2, 4]
    #   A_2 = 4 ; A_1 = -2 + .25*4 = -1 ; A_0 = -42 ; returns = [-40, 3, 6]
    rewards = torch.tensor([[1.0, -40.0], [2.0, 1.0], [3.0, 2.0]])
    values = torch.tensor([[4.0, 2.0], [6.0, 4.0], [8.0, 2.0]])
    next_values = torch.tensor([[6.0, 999.0], [10.0, 2.0], [2.0, 8.0]])
    terminated = torch.tensor([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
    episode_end = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    adv, ret = gae(rewards, values, next_values, terminated, episode_end, G, 0.5)
    torch.testing.assert_close(adv, torch.tensor([[0.25, -42.0], [1.0, -1.0], [-4.0, 4.0]]))
    torch.testing.assert_close(ret, torch.tensor([[4.25, -40.0], [7.0, 3.0], [4.0, 6.0]]))
    # A non-finite next value on a terminated step must not leak.
    next_values[0, 1] = float("inf")
    adv2, _ = gae(rewards, values, next_values, terminated, episode_end, G, 0.5)
    torch.testing.assert_close(adv2, adv)


def test_gae_long_rollout_matches_loop():
    g = torch.Generator().manual_seed(1)
    T, N, gamma, lam = 200, 3, 0.99, 0.95
    r, v, nv = (torch.randn(T, N, generator=g, dtype=torch.float64) for _ in range(3))
    term = (torch.rand(T, N, generator=g) < 0.05).double()
    end = torch.maximum(term, (torch.rand(T, N, generator=g) < 0.05).double())
    adv, _ = gae(r, v, nv, term, end, gamma, lam)
    ref, a = torch.zeros_like(r), torch.zeros(N, dtype=torch.float64)
    for t in reversed(range(T)):
        a = r[t] + gamma * (1 - term[t]) * nv[t] - v[t] + gamma * lam * (1 - end[t]) * a
        ref[t] = a
    torch.testing.assert_close(adv, ref)


def test_return_normalizer_sequence():
    n = ReturnNormalizer()
    torch.testing.assert_close(n.scale, torch.tensor(1.0))  # both EMAs start at 0
    # returns 0..100: p5 = 5, p95 = 95 (linear interpolation at positions 5 and 95)
    n.update(torch.arange(101.0))
    torch.testing.assert_close(n.low, torch.tensor(0.05))
    torch.testing.assert_close(n.high, torch.tensor(0.95))
    torch.testing.assert_close(n.scale, torch.tensor(1.0))  # max(1, 0.9)
    # again: low = .99*.05 + .05 = .0995, high = .99*.95 + .95 = 1.8905, scale = max(1, 1.791)
    n.update(torch.arange(101.0).view(101, 1))
    torch.testing.assert_close(n.low, torch.tensor(0.0995))
    torch.testing.assert_close(n.high, torch.tensor(1.8905))
    torch.testing.assert_close(n.scale, torch.tensor(1.791))

    m = ReturnNormalizer()
    m.update(torch.arange(10001.0))  # p5 = 500, p95 = 9500 -> low 5, high 95, scale 90
    torch.testing.assert_close(m(), torch.tensor(90.0))
    m.update(torch.zeros(7))  # p5 = p95 = 0 -> low 4.95, high 94.05, scale 89.1
    torch.testing.assert_close(m.low, torch.tensor(4.95))
    torch.testing.assert_close(m.high, torch.tensor(94.05))
    torch.testing.assert_close(m(torch.tensor([89.1, -178.2])), torch.tensor([1.0, -2.0]))

    # state round trip
    k = ReturnNormalizer()
    k.load_state_dict(m.state_dict())
    assert all(isinstance(t, torch.Tensor) for t in m.state_dict().values())
    torch.testing.assert_close(k.scale, m.scale)
    k.update(torch.zeros(3)), m.update(torch.zeros(3))
    torch.testing.assert_close(k.scale, m.scale)
    with pytest.raises(ValueError, match="decay"):
        ReturnNormalizer(decay=1.0)


def test_shape_errors_are_named():
    with pytest.raises(AssertionError, match="soft_values"):
        imagined_nstep_targets(R, C, V[:3], G)
    with pytest.raises(AssertionError, match="conts"):
        lambda_returns(R, C[:2], V, G, 0.9)
    with pytest.raises(AssertionError, match="episode_end"):
        gae(R, R, R, R, R[:2], G, 0.9)
