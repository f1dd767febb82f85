import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from parscale.server.scene import Scene  # noqa: E402
from parscale.server.system import ParticleSystem  # noqa: E402

#: The paper's cooled sphere (Table 1).
COOLED = dict(radius=5e-3, rho=1000.0, c=300.0, lam=1.0, h=100.0, T0=800.0, T_env=300.0)


def make_scene(nodes=20, *, kind="flux", integrator="auto", rtol=1e-6, atol=1e-6,
               rho=1000.0, c=300.0, lam=1.0, emissivity=0.0, **boundary) -> Scene:
    return Scene.from_dict({
        "grid": {"nodes": nodes},
        "material": {"density": rho, "heat_capacity": c, "conductivity": lam,
                     "emissivity": emissivity},
        "boundary": {"kind": kind, **boundary},
        "solver": {"integrator": integrator, "rtol": rtol, "atol": atol},
    })


def make_system(nodes=20, n=1, *, radius=5e-3, T0=800.0, **scene_kw) -> ParticleSystem:
    system = ParticleSystem(make_scene(nodes, **scene_kw))
    system.add(np.arange(n), radius, T0)
    return system


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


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

    def __init__(self, tmp_path, nodes=12, integrator="auto", bind="tcp://127.0.0.1:*",
                 extra=(), scene_toml=None, *, args=None, name="server"):
        """``args`` replaces the scene options (e.g. ``["--restore", FILE]``); ``name``
        names the log file, so that several servers can share ``tmp_path``."""
        import re
        import subprocess
        import time

        self.scene_path = None
        if args is None:
            scene = tmp_path / "scene.toml"
            scene.write_text(scene_toml if scene_toml is not None
                             else SCENE_TOML.format(nodes=nodes, integrator=integrator))
            self.scene_path = scene
            args = ["--scene", str(scene)]
        self.log_path = tmp_path / f"{name}.log"
        self._log = open(self.log_path, "w+")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "parscale.server.cli", "serve", *args,
             "--bind", bind, "--log-level", "DEBUG", *extra],
            stdout=subprocess.DEVNULL, stderr=self._log)
        deadline = time.monotonic() + 20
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
        import signal
        import subprocess

        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM if sig is None else sig)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def server(tmp_path):
    proc = ServerProcess(tmp_path)
    yield proc
    proc.stop()


class SceneServer(ServerProcess):
    """A ``parscale serve`` process on a scene written by the test (``scene_toml``);
    ``material`` is that scene's material, to compare with what ``hello`` reports."""

    def __init__(self, tmp_path, scene_toml, **kw):
        super().__init__(tmp_path, scene_toml=scene_toml, **kw)
        self.material = Scene.from_file(self.scene_path).material
