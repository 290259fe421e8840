"""Process set-up for the simulator: keep its console quiet.

MetaDrive's top-down view calls ``pygame.init()``, which initialises SDL's audio and video
subsystems. On a machine without a sound card SDL's ALSA backend prints ten ``ALSA lib ...
Unknown PCM default`` lines to stderr, and its video probe prints ``XDG_RUNTIME_DIR is invalid``,
once per simulator process (every evaluation worker). The task needs neither sound nor a window
(the top-down surfaces are off-screen and identical under the dummy drivers: tested), so every
simulator process selects SDL's dummy drivers before pygame / Panda3D are imported. A driver the
user chose explicitly (the variable already set) is left alone.
"""

from __future__ import annotations

import os

QUIET_SDL = {"SDL_AUDIODRIVER": "dummy", "SDL_VIDEODRIVER": "dummy"}


def quiet_simulator() -> None:
    """Select SDL's dummy audio/video drivers in this process (and the processes it starts)."""
    for key, value in QUIET_SDL.items():
        os.environ.setdefault(key, value)
