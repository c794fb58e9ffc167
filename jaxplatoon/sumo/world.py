"""A platoon on a straight single-lane road in SUMO, stepped at our dt.

:class:`SumoWorld` writes its network (a plain-XML node and edge file turned into a
``.net.xml`` by SUMO's ``netconvert``) and its routes (one vehicle type per role, one
vehicle per platoon member) into a temporary folder, starts SUMO in process (``libsumo``;
``traci`` over a socket where libsumo is missing) and places the platoon at our spacings
and speeds. Spacings are bumper-to-bumper gaps (SUMO's ``getLeader`` gap), each vehicle
:data:`LENGTH` m long, so a gap at or below 0 is a collision in both simulators; SUMO
detects it itself (``collision.mingap-factor 0``, ``collision.action warn``).

**The step.** SUMO's default update (``step_method="euler"``) is semi-implicit Euler:
``v(t+1) = v(t) + dt a(t)``, then ``x(t+1) = x(t) + dt v(t+1)``; every vehicle plans from
the state at t, as ours. Our simulator moves positions by the speeds at t
(``PlatoonConfig.position_update="explicit"``); ``"semi_implicit"`` is SUMO's. SUMO's
``step_method="ballistic"`` moves by ``dt (v(t) + v(t+1)) / 2`` and has no counterpart here.

**Who drives.** The HDVs are SUMO's drivers (:data:`DRIVERS`). The head, the CAV when a
controller drives it, and an HDV while a scenario overrides it follow the speeds we set
(``setSpeed`` with speed mode 0: SUMO checks nothing, so the CAV can collide), the
speed at t + 1 of ``v + dt a`` (floored at 0).
"""

from __future__ import annotations

import importlib
import importlib.util
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from jaxplatoon.config import IDMConfig, PlatoonConfig

LENGTH = 5.0  # m, every vehicle's length
ROAD = 10_000.0  # m, the road's length
START = 2_000.0  # m, the head's position at the start
LANE_SPEED = 30.0  # m/s, the lane's limit: the drivers' desired speed (our v0 and v_max)
STEP_METHODS = ("euler", "ballistic")
INSTALL = "pip install 'jaxplatoon[sumo]'"


def _idm(cfg: IDMConfig, a_min: float) -> dict:
    """SUMO's IDM with our parameters: s0 is SUMO's minGap, T its tau; braking beyond
    ``decel`` allowed down to our a_min (``emergencyDecel``)."""
    return {
        "carFollowModel": "IDM",
        "accel": cfg.a,
        "decel": cfg.b,
        "emergencyDecel": -a_min,
        "tau": cfg.time_gap,
        "minGap": cfg.s0,
        "delta": cfg.delta,
    }


# SUMO's drivers of the HDVs, by name: the vehicle-type attributes each sets; every other
# attribute is SUMO's default (Krauss: accel 2.6, decel 4.5, tau 1, minGap 2.5, sigma 0.5;
# EIDM: SUMO's defaults). ``idm`` is ours (IDMConfig), the cross-check's model.
DRIVERS = {
    "krauss": lambda platoon: {"carFollowModel": "Krauss"},
    "idm": lambda platoon: _idm(platoon.idm, platoon.a_min),
    "eidm": lambda platoon: {"carFollowModel": "EIDM"},
}


class SumoMissing(ValueError):
    """SUMO (the ``sumo`` extra) is not installed."""


class SumoError(ValueError):
    """SUMO refused the platoon or failed mid-run; the message says where."""


def available() -> bool:
    """Whether SUMO and a client of it are installed."""
    return all(importlib.util.find_spec(m) is not None for m in ("sumo",)) and any(
        importlib.util.find_spec(m) is not None for m in ("libsumo", "traci")
    )


def api():
    """The SUMO client module: ``libsumo`` (in process), else ``traci``; a
    :class:`SumoMissing` naming the extra where neither is installed."""
    for name in ("libsumo", "traci"):
        if importlib.util.find_spec(name) is not None:
            return importlib.import_module(name)
    raise SumoMissing(f"SUMO is not installed: {INSTALL}")


def binary(name: str) -> str:
    """The path of SUMO's tool ``name`` (``sumo``, ``netconvert``)."""
    try:
        import sumo
    except ImportError:
        raise SumoMissing(f"SUMO is not installed: {INSTALL}") from None
    path = Path(sumo.SUMO_HOME) / "bin" / name
    if not path.exists():
        raise SumoMissing(f"SUMO's {name} is missing from {path.parent}: {INSTALL}")
    return str(path)


def _attrs(d: dict) -> str:
    return " ".join(f'{k}="{v}"' for k, v in d.items())


def _types(platoon: PlatoonConfig, drivers: str) -> str:
    common = {"length": LENGTH, "maxSpeed": LANE_SPEED, "speedFactor": 1, "speedDev": 0}
    free = {"accel": 10, "decel": 10, "emergencyDecel": 10, "minGap": 0}  # speeds we set
    hdv = {**common, **DRIVERS[drivers](platoon)}
    return "\n".join(
        f'  <vType id="{name}" {_attrs(a)}/>'
        for name, a in (("set", {**common, **free}), ("hdv", hdv))
    )


def write_files(folder: Path, platoon: PlatoonConfig, drivers: str, s0, v0, driven) -> Path:
    """The network (``road.net.xml``, built by netconvert) and the routes
    (``platoon.rou.xml``: the two vehicle types and the platoon) in ``folder``.

    ``s0``, ``v0`` (n,): the platoon's gaps (entry 0 unused) and speeds; ``driven`` (n,)
    bool: the vehicles whose speeds we set (type ``set``), the others SUMO's drivers."""
    (folder / "road.nod.xml").write_text(
        f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{ROAD}" y="0"/></nodes>\n'
    )
    (folder / "road.edg.xml").write_text(
        f'<edges><edge id="road" from="a" to="b" numLanes="1" speed="{LANE_SPEED}"/></edges>\n'
    )
    cmd = [binary("netconvert"), "-n", "road.nod.xml", "-e", "road.edg.xml", "-o",
           "road.net.xml", "--no-turnarounds", "--no-warnings"]  # fmt: skip
    done = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    if done.returncode != 0:
        raise SumoError(f"netconvert failed: {done.stderr.strip()}")
    x = START - np.concatenate([[0.0], np.cumsum(np.asarray(s0[1:], float) + LENGTH)])
    vehicles = "\n".join(
        f'  <vehicle id="v{i}" type="{"set" if driven[i] else "hdv"}" route="r" depart="0" '
        f'departPos="{x[i]:.6f}" departSpeed="{float(v0[i]):.6f}" insertionChecks="none"/>'
        for i in range(platoon.n)
    )
    (folder / "platoon.rou.xml").write_text(
        f'<routes>\n{_types(platoon, drivers)}\n  <route id="r" edges="road"/>\n'
        f"{vehicles}\n</routes>\n"
    )
    return folder


class SumoWorld:
    """One SUMO simulation of a platoon: :meth:`state` reads it, :meth:`step` moves it.

    Use as a context manager (SUMO is closed and the folder removed on exit)::

        with SumoWorld(platoon, "idm", s0, v0, driven) as world:
            s, v = world.state()
            s, v, collided = world.step(v_set)
    """

    def __init__(self, platoon, drivers, s0, v0, driven, step_method="euler", seed=0):
        if drivers not in DRIVERS:
            raise ValueError(f"unknown SUMO drivers {drivers!r}; one of {sorted(DRIVERS)}")
        if step_method not in STEP_METHODS:
            raise ValueError(f"step_method must be one of {STEP_METHODS}, got {step_method!r}")
        s0, v0 = np.asarray(s0, float), np.asarray(v0, float)
        if not (np.all(s0[1:] > 0) and np.all(v0 >= 0) and np.all(v0 <= LANE_SPEED)):
            raise SumoError(
                f"SUMO cannot place this platoon: gaps {np.round(s0[1:], 3).tolist()} m must "
                f"be > 0 and speeds {np.round(v0, 3).tolist()} m/s in [0, {LANE_SPEED:g}]"
            )
        if np.sum(s0[1:] + LENGTH) > START:
            raise SumoError(f"SUMO cannot place this platoon: longer than {START:g} m")
        self.platoon, self.n, self.dt = platoon, platoon.n, float(platoon.dt)
        self.driven, self.ids = np.asarray(driven, bool), [f"v{i}" for i in range(platoon.n)]
        self.traci = api()
        self._dir = Path(tempfile.mkdtemp(prefix="jaxplatoon_sumo_"))
        try:
            write_files(self._dir, platoon, drivers, s0, v0, self.driven)
        except BaseException:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        self._start(step_method, seed)
        self._check_placed(s0, v0)

    def _start(self, step_method: str, seed: int) -> None:
        d = self._dir
        args = [binary("sumo"), "-n", str(d / "road.net.xml"), "-r", str(d / "platoon.rou.xml"),
                "--step-length", str(self.dt), "--no-step-log", "--no-warnings",
                "--collision.action", "warn", "--collision.mingap-factor", "0",
                "--seed", str(int(seed)), "--step-method.ballistic",
                "true" if step_method == "ballistic" else "false"]  # fmt: skip
        try:
            self.traci.start(args)
            self.traci.simulationStep()  # inserts the platoon where we put it, unmoved
        except Exception as err:  # libsumo.TraCIException, traci.FatalTraCIError, OSError
            self.close()
            raise SumoError(f"SUMO did not start: {err}") from None
        self._modes, self.t, self.reported = {}, 0, []
        for i in np.flatnonzero(self.driven):
            self.traci.vehicle.setSpeedMode(self.ids[i], 0)

    def _check_placed(self, s0, v0) -> None:
        present = set(self.traci.vehicle.getIDList())
        missing = [i for i in self.ids if i not in present]
        if missing:
            why = f"{', '.join(missing)} not inserted"
        else:
            s, v = self.state()
            if np.allclose(s[1:], s0[1:], atol=1e-3) and np.allclose(v, v0, atol=1e-3):
                return
            why = f"placed at gaps {np.round(s[1:], 3).tolist()}, speeds {np.round(v, 3).tolist()}"
        self.close()
        raise SumoError(f"SUMO cannot place this platoon: {why}")

    def state(self):
        """``(s, v)``, each (n,): gaps to the vehicle ahead (entry 0: the config's s*) and
        speeds, from SUMO."""
        vehicle = self.traci.vehicle
        x = np.array([vehicle.getLanePosition(i) for i in self.ids])
        v = np.array([vehicle.getSpeed(i) for i in self.ids])
        s = np.concatenate([[self.platoon.s_star], x[:-1] - LENGTH - x[1:]])
        return s, v

    def step(self, v_set):
        """One step of ``dt``: the vehicles with a finite ``v_set[i]`` (n,) drive at that
        speed at t + 1 (speed mode 0), the others by SUMO's driver (an overridden HDV
        returns to it). Returns ``(s, v, collided)`` at t + 1: ``collided`` where SUMO
        reports a collision or a gap is at or below 0 (ours: a gap of exactly 0 SUMO does
        not count); SUMO's reports are kept in :attr:`reported` as ``(step, collider,
        victim)``, vehicle indices."""
        try:
            return self._step(v_set)
        except SumoError:
            raise
        except Exception as err:  # libsumo.TraCIException, traci.FatalTraCIError
            raise SumoError(f"step {self.t + 1}: SUMO failed: {err}") from None

    def _step(self, v_set):
        vehicle = self.traci.vehicle
        for i, target in enumerate(v_set):
            vid = self.ids[i]
            if np.isfinite(target):
                if vid not in self._modes and not self.driven[i]:
                    self._modes[vid] = vehicle.getSpeedMode(vid)
                    vehicle.setSpeedMode(vid, 0)
                vehicle.setSpeed(vid, max(0.0, float(target)))
            elif vid in self._modes:  # an override ended: SUMO's driver again
                vehicle.setSpeed(vid, -1)
                vehicle.setSpeedMode(vid, self._modes.pop(vid))
        self.traci.simulationStep()
        self.t += 1
        for c in self.traci.simulation.getCollisions():
            self.reported.append((self.t, int(c.collider[1:]), int(c.victim[1:])))
        present = set(vehicle.getIDList())
        if any(i not in present for i in self.ids):
            raise SumoError(f"step {self.t}: a vehicle left SUMO's road (teleported or arrived)")
        s, v = self.state()
        hit = bool(self.reported and self.reported[-1][0] == self.t)
        return s, v, hit or bool(np.any(s[1:] <= 0))

    def close(self) -> None:
        try:
            self.traci.close()
        except Exception:  # not started, or already closed
            pass
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def sumo_version() -> str:
    """SUMO's version, e.g. ``1.28.0`` (the ``eclipse-sumo`` package's)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("eclipse-sumo")
    except PackageNotFoundError:
        return "unknown"
