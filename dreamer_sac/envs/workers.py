"""Run the driving task in worker processes.

MetaDrive allows one engine per process, so parallel environments, evaluation beside training and
asynchronous stepping (the simulator steps while the learner updates) all use subprocesses. A
worker is started with the ``spawn`` method (no inherited Panda3D/torch state) and talks over a
pipe. A worker that dies or does not answer within ``timeout`` seconds raises
:class:`WorkerError` naming what happened; :meth:`EnvWorker.restart` replaces it.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from typing import Any, Callable, Dict, Optional

import numpy as np


class WorkerError(RuntimeError):
    """A simulator worker died, hung past its timeout, or raised; the message says which."""


def _worker_main(conn, factory: Callable[[], Any]) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from dreamer_sac.envs.runtime import quiet_simulator

    quiet_simulator()  # no ALSA / SDL lines from the simulator's pygame.init (envs/runtime.py)
    try:
        env = factory()
    except BaseException as exc:  # report construction errors instead of dying silently
        conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
        conn.close()
        return
    conn.send(("ready", {"observation_space": env.observation_space, "action_space": env.action_space}))
    try:
        while True:
            try:
                cmd, payload = conn.recv()
            except EOFError:
                break
            try:
                if cmd == "step":
                    conn.send(("ok", env.step(payload)))
                elif cmd == "reset":
                    conn.send(("ok", env.reset(**payload)))
                elif cmd == "call":
                    name, args, kwargs = payload
                    conn.send(("ok", getattr(env, name)(*args, **kwargs)))
                elif cmd == "close":
                    conn.send(("ok", None))
                    break
                else:
                    conn.send(("error", f"unknown command {cmd!r}"))
            except BaseException as exc:
                conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        try:
            env.close()
        except Exception:
            pass
        conn.close()


class EnvWorker:
    """One environment in its own process, with a gymnasium-like blocking API and a split
    ``step_async`` / ``step_wait`` so the caller can compute while the simulator steps."""

    def __init__(self, factory: Callable[[], Any], timeout: float = 120.0, start_timeout: float = 300.0,
                 name: str = "env"):
        self.factory = factory
        self.timeout = float(timeout)
        self.start_timeout = float(start_timeout)
        self.name = name
        self._ctx = mp.get_context("spawn")
        self.restarts = 0
        self._pending = False
        self._start()

    # ------------------------------------------------------------------ process management
    def _start(self) -> None:
        self._conn, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_worker_main, args=(child, self.factory), daemon=True,
                                       name=f"dreamer-sac-{self.name}")
        self._proc.start()
        child.close()
        status, payload = self._receive(self.start_timeout, "start")
        if status != "ready":
            self._kill()
            raise WorkerError(f"{self.name} worker failed to start: {payload}")
        self.observation_space = payload["observation_space"]
        self.action_space = payload["action_space"]
        self._pending = False

    def _receive(self, timeout: float, what: str):
        if not self._conn.poll(timeout):
            alive = self._proc.is_alive()
            self._kill()
            raise WorkerError(
                f"{self.name} worker (pid {self._proc.pid}) " +
                (f"did not answer '{what}' within {timeout:.0f} s (hung)" if alive else
                 f"died during '{what}' (exit code {self._proc.exitcode})"))
        try:
            return self._conn.recv()
        except (EOFError, ConnectionResetError, OSError):
            self._kill()
            raise WorkerError(f"{self.name} worker (pid {self._proc.pid}) died during '{what}' "
                              f"(exit code {self._proc.exitcode})") from None

    def _request(self, cmd: str, payload: Any, timeout: Optional[float] = None):
        self._send(cmd, payload)
        return self._result(cmd, timeout)

    def _send(self, cmd: str, payload: Any) -> None:
        if self._pending:
            raise WorkerError(f"{self.name} worker: '{cmd}' sent while a step is still pending")
        try:
            self._conn.send((cmd, payload))
        except (BrokenPipeError, OSError):
            self._kill()
            raise WorkerError(f"{self.name} worker (pid {self._proc.pid}) is gone (exit code {self._proc.exitcode})") from None

    def _result(self, what: str, timeout: Optional[float] = None):
        status, payload = self._receive(self.timeout if timeout is None else timeout, what)
        if status == "error":
            raise WorkerError(f"{self.name} worker raised during '{what}': {payload}")
        return payload

    def _kill(self) -> None:
        if self._proc.is_alive():
            self._proc.kill()
        self._proc.join(timeout=10)

    def restart(self) -> None:
        """Replace a dead or hung worker with a fresh one (the running episode is lost)."""
        try:
            self._conn.close()
        except Exception:
            pass
        self._kill()
        self.restarts += 1
        self._start()

    @property
    def pid(self) -> int:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    # ------------------------------------------------------------------ env API
    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        return self._request("reset", {"seed": seed, "options": options})

    @property
    def connection(self):
        """The pipe an answer arrives on (for ``multiprocessing.connection.wait`` over several workers)."""
        return self._conn

    def reset_async(self, seed: Optional[int] = None, options: Optional[dict] = None) -> None:
        self._send("reset", {"seed": seed, "options": options})
        self._pending = True

    def reset_wait(self):
        self._pending = False
        return self._result("reset")

    def step(self, action):
        self.step_async(action)
        return self.step_wait()

    def step_async(self, action) -> None:
        self._send("step", np.asarray(action, dtype=np.float32))
        self._pending = True

    def step_wait(self):
        self._pending = False
        return self._result("step")

    def call(self, name: str, *args, **kwargs):
        return self._request("call", (name, args, kwargs))

    def close(self) -> None:
        if self._proc.is_alive():
            try:
                if self._pending:
                    self._pending = False
                    self._conn.poll(self.timeout)
                    self._conn.recv()
                self._conn.send(("close", None))
                self._conn.poll(10)
            except Exception:
                pass
        try:
            self._conn.close()
        except Exception:
            pass
        self._kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class LocalEnv:
    """The same API as :class:`EnvWorker` for an env in this process (no overlap, no IPC); the
    ``*_async`` calls run when their answer is asked for. ``LocalEnv(lambda: env)`` wraps an env
    that exists already (one with only ``reset(options=)`` and ``step`` will do)."""

    def __init__(self, factory: Callable[[], Any]):
        self.factory = factory
        self.env = factory()
        self.observation_space = getattr(self.env, "observation_space", None)
        self.action_space = self.env.action_space
        self._action = None
        self._reset = None
        self.connection = None  # answers are computed when asked for: always ready

    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        return self.env.reset(**({} if seed is None else {"seed": seed}), options=options)

    def reset_async(self, seed: Optional[int] = None, options: Optional[dict] = None) -> None:
        self._reset = (seed, options)

    def reset_wait(self):
        (seed, options), self._reset = self._reset, None
        return self.reset(seed, options)

    def step(self, action):
        return self.env.step(action)

    def step_async(self, action) -> None:
        self._action = np.asarray(action, dtype=np.float32)

    def step_wait(self):
        action, self._action = self._action, None
        return self.env.step(action)

    def call(self, name: str, *args, **kwargs):
        return getattr(self.env, name)(*args, **kwargs)

    def close(self) -> None:
        self.env.close()


class EnvFactory:
    """Picklable factory of the environment ``config.kind`` names (envs/kinds.py; spawn needs
    pickling). The class is looked up here, in the parent process, and pickled by reference, so
    a kind registered at run time works in a worker process too."""

    def __init__(self, config, scenarios="train"):  # a set name or an envs.config.ScenarioSet
        from dreamer_sac.envs.kinds import env_class

        self.config = config
        self.scenarios = scenarios
        self.env_class = env_class(getattr(config, "kind", "metadrive"))

    def __call__(self):
        return self.env_class(self.config, scenarios=self.scenarios)


def first_ready(envs: Dict[int, Any], timeout: float) -> int:
    """The key of an env in ``envs`` (each with a request outstanding) whose answer has arrived:
    a local env at once, else the first worker to answer within ``timeout`` (else any of them, so
    its own wait reports the hang)."""
    from multiprocessing.connection import wait

    conns = {}
    for key, env in envs.items():
        if getattr(env, "connection", None) is None:
            return key
        conns[env.connection] = key
    ready = wait(list(conns), timeout)
    return conns[ready[0]] if ready else next(iter(envs))
