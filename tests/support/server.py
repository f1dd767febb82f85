"""A real ``parscale serve`` process on a free loopback port, for socket-level tests and
the server benchmarks."""

import re
import signal
import subprocess
import sys
import time

from parscale.server.scene import Scene

SCENE_TOML = """
[grid]
nodes = {nodes}
[material]
density = 1000.0
heat_capacity = 300.0
conductivity = 1.0
[boundary]
T_fluid = 300.0
h_fluid = 100.0
[solver]
integrator = "{integrator}"
"""


class ServerProcess:
    """A real ``parscale serve`` process on a free loopback port."""

    def __init__(
        self,
        tmp_path,
        nodes=12,
        integrator="auto",
        bind="tcp://127.0.0.1:*",
        extra=(),
        scene_toml=None,
        *,
        args=None,
        name="server",
        log_level="DEBUG",
        new_session=False,
        startup_timeout=20.0,
        launcher=(),
        scheme=None,
    ):
        """``args`` replaces the scene options (e.g. ``["--restore", FILE]``); ``name``
        names the log file (``tmp_path / f"{name}.log"``), so that several servers can share
        ``tmp_path``; ``new_session`` keeps a terminal's Ctrl-C from reaching the server
        (the benchmarks stop it themselves); ``launcher`` goes in front of the command
        (``mpirun -np K ...``: tests/support/mpi.py); ``scheme`` names the radial scheme
        of the default scene (else the heat scene's default, spectral)."""
        self.scene_path = None
        self.stopped_by = ""  # how stop() ended the process: a signal's name, or "" if it had
        if args is None:
            scene = tmp_path / "scene.toml"
            scene.write_text(
                scene_toml
                if scene_toml is not None
                else SCENE_TOML.format(nodes=nodes, integrator=integrator).replace(
                    "[grid]\n", "[grid]\n" + (f'scheme = "{scheme}"\n' if scheme else ""), 1
                )
            )
            self.scene_path = scene
            args = ["--scene", str(scene)]
        self.log_path = tmp_path / f"{name}.log"
        self._log = open(self.log_path, "w+")
        self.proc = subprocess.Popen(
            [
                *launcher,
                sys.executable,
                "-m",
                "parscale.server.cli",
                "serve",
                *args,
                "--bind",
                bind,
                "--log-level",
                log_level,
                *extra,
            ],
            stdout=subprocess.DEVNULL,
            stderr=self._log,
            start_new_session=new_session,
        )
        deadline = time.monotonic() + startup_timeout
        self.address = None
        while time.monotonic() < deadline and self.address is None:
            match = re.search(r"listening on (\S+)", self.log_path.read_text())
            if match:
                self.address = match.group(1)
            elif self.proc.poll() is not None:
                break
            else:
                time.sleep(0.05)
        if self.address is None:
            self.stop()
            raise RuntimeError(f"server did not start:\n{self.log_path.read_text()}")

    def log(self) -> str:
        return self.log_path.read_text()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig=None) -> int:
        """Stop with ``sig`` (SIGTERM by default) and return the exit code."""
        if self.proc.poll() is None:
            sig = signal.SIGTERM if sig is None else sig
            self.proc.send_signal(sig)
            try:
                self.proc.wait(10)
                self.stopped_by = signal.Signals(sig).name
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                self.stopped_by = "SIGKILL"
        self._log.close()
        return self.proc.returncode


class SceneServer(ServerProcess):
    """A ``parscale serve`` process on a scene written by the test (``scene_toml``);
    ``material`` is that scene's material, to compare with what ``hello`` reports."""

    def __init__(self, tmp_path, scene_toml, **kw):
        super().__init__(tmp_path, scene_toml=scene_toml, **kw)
        self.material = Scene.from_file(self.scene_path).material
