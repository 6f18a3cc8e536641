"""Starting the workstation: ``spreg demo`` (embedded phantom) and ``spreg serve`` (your CTs).

Both make a :class:`~app.workflow.Workflow` on the simulated devices
(:class:`~app.workflow_backend.SimBackend`), or for ``serve`` on real ones
(:class:`~app.workflow_devices.DeviceBackend`: OpenIGTLink tracker plus video, no robot, so
Drive records a manual survey), and serve it with
:class:`~app.ui.workstation.WorkstationApp` until Ctrl-C, on 127.0.0.1 unless a host is given.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from app.pipeline.phantom import PhantomConfig, cache_root, cached_phantom
from app.ui.workstation import WorkstationApp
from app.workflow import Workflow
from app.workflow_backend import Backend, SimBackend

__all__ = ["build_demo", "build_serve", "default_sessions_root", "serve_forever"]


def default_sessions_root() -> Path:
    """``$SPREG_SESSIONS``, else ``sessions/`` in the cache (``$SPREG_CACHE``)."""
    return Path(os.environ.get("SPREG_SESSIONS", cache_root() / "sessions"))


def _note(backend: SimBackend) -> str:
    kind = backend.model_choices()[0]
    return (f"Simulated patient, robot, EM tracker and endoscope. **{backend.model_note(kind)}**"
            "\n\nSteps: take control, then go down the *Procedure* tab from 1 to 6; the "
            "*Views* tab shows the live and virtual endoscope side by side.")


def build_demo(config: PhantomConfig, *, host: str = "127.0.0.1", port: int = 8080,
               sessions_root: str | os.PathLike | None = None, sim_seed: int = 0,
               backend: SimBackend | None = None) -> WorkstationApp:
    """The embedded demo: the synthetic phantom (built and cached on first use) offered by
    a one-click button, the simulator, and the shipped weights or the oracle."""
    folder = cached_phantom(config)
    backend = backend or SimBackend()
    wf = Workflow(ct_roots=[folder], sessions_root=sessions_root or default_sessions_root(),
                  backend=backend, case_id=f"phantom-seed{config.seed}", sim_seed=sim_seed)
    return WorkstationApp(wf, title="SpReg workstation (demo)", note=_note(backend),
                          demo_ct=folder / "dicom", host=host, port=port)


def build_serve(ct_roots: Sequence[str | os.PathLike], *, host: str = "127.0.0.1",
                port: int = 8080, sessions_root: str | os.PathLike | None = None,
                sim_seed: int = 0, backend: Backend | None = None) -> WorkstationApp:
    """The workstation over CTs under ``ct_roots`` (browsable from the page, or uploaded),
    on the simulator unless ``backend`` (e.g. a :class:`DeviceBackend`) is given."""
    backend = backend or SimBackend()
    wf = Workflow(ct_roots=ct_roots, sessions_root=sessions_root or default_sessions_root(),
                  backend=backend, sim_seed=sim_seed)
    note = _note(backend) if isinstance(backend, SimBackend) else (
        f"**{backend.model_note(backend.model_choices()[0])}**\n\nSteps: take control, then go "
        "down the *Procedure* tab from 1 to 6.")
    return WorkstationApp(wf, title="SpReg workstation", note=note, host=host, port=port)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def serve_forever(app: WorkstationApp, host: str) -> None:
    """Print the address and serve until Ctrl-C or SIGTERM (``kill``, systemd, docker
    stop), either of which stops a running drive and closes its session before exiting."""
    shown = "localhost" if host in ("127.0.0.1", "localhost") else host
    print(f"SpReg workstation at http://{shown}:{app.port}  (Ctrl-C to stop)")
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
