"""Frozen, validated configuration of the platoon world (spec sections 2 and 3).

Every dataclass checks itself when built and raises a ``ValueError`` that names the
offending field and its allowed range. The configuration is plain Python (hashable,
static under ``jit``); :func:`jaxplatoon.env.make_params` turns it into the array-valued
:class:`~jaxplatoon.env.EnvParams` that the pure functions take.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field


def _finite(obj) -> None:
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        values = value if isinstance(value, tuple) else (value,)
        for x in values:
            if isinstance(x, float | int) and not isinstance(x, bool) and not math.isfinite(x):
                raise ValueError(f"{type(obj).__name__}.{f.name} must be finite, got {value!r}")


def require(ok: bool, obj, name: str, allowed: str) -> None:
    """The one validation helper of every config class: a ``ValueError`` naming the class,
    the field, its allowed range and the value, e.g. ``PlatoonConfig.n must be an integer
    >= 3, got 2``."""
    if not ok:
        raise ValueError(
            f"{type(obj).__name__}.{name} must be {allowed}, got {getattr(obj, name)!r}"
        )


@dataclass(frozen=True)
class OVMConfig:
    """Optimal velocity model ``a = alpha (V(s) - v) + beta (v_prev - v)``."""

    alpha: float = 0.6
    beta: float = 0.9
    s_st: float = 5.0  # m, stop spacing
    s_go: float = 35.0  # m, free-flow spacing
    v_max: float = 30.0  # m/s

    def __post_init__(self):
        _finite(self)
        require(self.alpha > 0, self, "alpha", "> 0")
        require(self.beta >= 0, self, "beta", ">= 0")
        require(self.s_st >= 0, self, "s_st", ">= 0")
        require(self.s_go > self.s_st, self, "s_go", f"> s_st = {self.s_st}")
        require(self.v_max > 0, self, "v_max", "> 0")


@dataclass(frozen=True)
class IDMConfig:
    """Intelligent driver model. The default time gap puts its equilibrium at (20 m, 15 m/s)."""

    v0: float = 30.0  # m/s, desired speed
    time_gap: float = 1.1576611  # s; s0 + 15 T = 20 sqrt(1 - (15/30)^4)
    s0: float = 2.0  # m, jam distance
    a: float = 1.5  # m/s^2, maximum acceleration
    b: float = 2.0  # m/s^2, comfortable deceleration
    delta: float = 4.0

    def __post_init__(self):
        _finite(self)
        for name in ("v0", "time_gap", "a", "b", "delta"):
            require(getattr(self, name) > 0, self, name, "> 0")
        require(self.s0 >= 0, self, "s0", ">= 0")


@dataclass(frozen=True)
class HeterogeneityConfig:
    """Uniform ranges of per-vehicle OVM parameters (the DeeP-LCC study's ranges)."""

    alpha: tuple[float, float] = (0.45, 0.80)
    beta: tuple[float, float] = (0.60, 1.00)
    s_go: tuple[float, float] = (34.0, 38.0)

    def __post_init__(self):
        _finite(self)
        for name in ("alpha", "beta", "s_go"):
            lo_hi = getattr(self, name)
            require(
                len(lo_hi) == 2 and 0 < lo_hi[0] <= lo_hi[1],
                self,
                name,
                "a range (lo, hi), 0<lo<=hi",
            )


@dataclass(frozen=True)
class RewardConfig:
    """Weights and thresholds of the reward (spec section 3)."""

    w_stability: float = 1.0
    w_efficiency: float = 1.0
    w_safety: float = 1.0
    kappa: float = 1.0  # weight of each follower's speed deviation
    headway_threshold: float = 2.5  # s; headway >= this costs -1
    ttc_threshold: float = 4.0  # s
    ttc_floor: float = 0.01  # s; TTC is floored here so log(TTC/4) >= log(0.0025)
    follower_ttc_weights: tuple[float, ...] = ()  # e.g. (0.5, 0.1) as in the authors' code
    collision_penalty: float = 100.0  # subtracted on the terminal (collision) step
    # how many followers (nearest first) the stability term counts: None = all of them (the
    # paper's sum over j > c); the authors' code counts the CAV and HDV 3 only, i.e. 1
    stability_followers: int | None = field(default=None, metadata={"optional": True})
    # a collision ends the episode (``terminated``); the authors' code runs on to 400 steps
    terminate_on_collision: bool = field(default=True, metadata={"optional": True})

    def __post_init__(self):
        _finite(self)
        for name in ("w_stability", "w_efficiency", "w_safety", "kappa", "collision_penalty"):
            require(getattr(self, name) >= 0, self, name, ">= 0")
        require(self.headway_threshold > 0, self, "headway_threshold", "> 0")
        require(self.ttc_threshold > 0, self, "ttc_threshold", "> 0")
        require(0 < self.ttc_floor < self.ttc_threshold, self, "ttc_floor", "in (0, ttc_threshold)")
        require(
            all(w >= 0 for w in self.follower_ttc_weights),
            self,
            "follower_ttc_weights",
            "non-negative",
        )
        k = self.stability_followers
        ok = k is None or (isinstance(k, int) and not isinstance(k, bool) and k >= 0)
        require(ok, self, "stability_followers", "None (all followers) or an integer >= 0")
        require(
            isinstance(self.terminate_on_collision, bool),
            self,
            "terminate_on_collision",
            "True or False",
        )

    def replace(self, **changes) -> RewardConfig:
        """A copy with ``changes`` applied (and validated)."""
        return dataclasses.replace(self, **changes)


REWARD_PRESETS = {
    # spec section 3: every follower in the stability term, the CAV's TTC only, a terminal
    # collision penalty of 100 and a collision ends the episode
    "paper": RewardConfig(),
    # the authors' platoon_env.py: follower TTC terms weighted 0.5 (HDV 3) and 0.1 (HDV 4),
    # stability over the CAV and HDV 3 only, no collision penalty and no termination
    "authors": RewardConfig(
        follower_ttc_weights=(0.5, 0.1),
        stability_followers=1,
        collision_penalty=0.0,
        terminate_on_collision=False,
    ),
}


# The human driver models (jaxplatoon.car_following.MODELS, keyed by these names), each
# with whether it has heterogeneity ranges to sample drivers from. The config names them
# so it needs nothing above it; car_following checks at import that its registry agrees.
CAR_FOLLOWING = {"ovm": True, "idm": False}

# The CAV barriers of the safety layer (jaxplatoon.barriers.BARRIERS, keyed by these names):
# the paper's h_c = s_c - tau v_c, and one robust to the car ahead braking at up to b_lead.
BARRIERS = ("paper", "robust")
# How a step moves positions (jaxplatoon.dynamics.euler_step): from the speeds at t (the
# paper's explicit Euler), or from those at t + 1 (semi-implicit Euler, SUMO's default
# update; jaxplatoon.sumo).
POSITION_UPDATES = ("explicit", "semi_implicit")
# What a CAV whose leader is a CAV knows of it (jaxplatoon.multi.layer): nothing more than
# of a human driver ("independent", the paper's decentralised layer, its acceleration
# estimated as 0), or its command of this step, communicated ("cooperative": the CAVs
# decide front to back, each reading the command of the CAV ahead as its leader's
# acceleration in the feasibility row).
COOPERATION = ("independent", "cooperative")


@dataclass(frozen=True)
class PlatoonConfig:
    """The platoon, its drivers and the training scenario.

    Vehicles are indexed 0..n-1 front to back; 0 is the head, ``cav`` the CAV. Several
    CAVs are named by ``cavs`` (sorted positions, at least two; ``cav`` is then the first):
    each has its own leader (the vehicle ahead of it) and its own followers, the HDVs
    behind it up to the next CAV (:mod:`jaxplatoon.subplatoons`). ``cavs=(c,)`` is the
    one-CAV platoon ``cav=c`` and is stored as it.
    """

    n: int = 5
    cav: int = 2
    dt: float = 0.1  # s
    episode_steps: int = 400
    s_star: float = 20.0  # m, equilibrium spacing
    v_star: float = 15.0  # m/s, equilibrium speed
    a_min: float = -5.0  # m/s^2
    a_max: float = 5.0  # m/s^2
    tau: float = 0.3  # s, minimum time headway of the CBFs
    model: str = "ovm"
    ovm: OVMConfig = field(default_factory=OVMConfig)
    idm: IDMConfig = field(default_factory=IDMConfig)
    heterogeneous: bool = False
    heterogeneity: HeterogeneityConfig = field(default_factory=HeterogeneityConfig)
    v_max_head: float = 30.0  # m/s, the head's speed cap in its random walk
    head_noise_std: float = 2.0  # m/s^2, std of the head's random-walk acceleration
    init_noise: float = 0.0  # std of the initial spacing (m) and speed (m/s) perturbation
    reward: RewardConfig = field(default_factory=RewardConfig)
    # The safety layer's CAV barrier (one of BARRIERS), the braking bound of the car ahead
    # the robust barrier assumes (m/s^2) and the gap it keeps at standstill (m). The robust
    # barrier is the default, chosen by the reproduction's "Robust to the car ahead"
    # (results/REPORT.md); files written before the field existed used the paper's.
    barrier: str = field(default="robust", metadata={"optional": True, "missing": "paper"})
    b_lead: float = field(default=5.0, metadata={"optional": True})
    standstill_gap: float = field(default=2.0, metadata={"optional": True})
    position_update: str = field(default="explicit", metadata={"optional": True})
    cavs: tuple[int, ...] = field(default=(), metadata={"optional": True})
    cooperation: str = field(default="independent", metadata={"optional": True})

    def __post_init__(self):
        _finite(self)
        require(isinstance(self.n, int) and self.n >= 3, self, "n", "an integer >= 3")
        _check_cavs(self)
        require(
            isinstance(self.cav, int) and 1 <= self.cav <= self.n - 1,
            self,
            "cav",
            f"an integer in [1, n-1] = [1, {self.n - 1}]",
        )
        require(self.dt > 0, self, "dt", "> 0")
        require(
            isinstance(self.episode_steps, int) and self.episode_steps >= 1,
            self,
            "episode_steps",
            "an integer >= 1",
        )
        require(self.s_star > 0, self, "s_star", "> 0")
        require(self.v_star > 0, self, "v_star", "> 0")
        require(self.a_min < self.a_max, self, "a_min", f"< a_max = {self.a_max}")
        require(self.a_min < 0, self, "a_min", "< 0")
        require(self.tau > 0, self, "tau", "> 0")
        require(self.model in CAR_FOLLOWING, self, "model", f"one of {tuple(CAR_FOLLOWING)}")
        require(
            not self.heterogeneous or CAR_FOLLOWING[self.model],
            self,
            "heterogeneous",
            f"False for model {self.model!r} (it has no heterogeneity ranges)",
        )
        require(self.v_max_head >= self.v_star, self, "v_max_head", f">= v_star = {self.v_star}")
        require(self.head_noise_std >= 0, self, "head_noise_std", ">= 0")
        require(self.init_noise >= 0, self, "init_noise", ">= 0")
        require(self.v_star <= self.ovm.v_max, self, "v_star", f"<= ovm.v_max = {self.ovm.v_max}")
        require(self.barrier in BARRIERS, self, "barrier", f"one of {BARRIERS}")
        require(
            self.position_update in POSITION_UPDATES,
            self,
            "position_update",
            f"one of {POSITION_UPDATES}",
        )
        require(self.cooperation in COOPERATION, self, "cooperation", f"one of {COOPERATION}")
        require(self.b_lead > 0, self, "b_lead", "> 0 (m/s^2, the car ahead's braking bound)")
        require(self.standstill_gap > 0, self, "standstill_gap", "> 0 (m)")
        if self.barrier == "robust":
            from jaxplatoon.barriers import equilibrium_margin

            margin = equilibrium_margin(self)
            require(
                margin > 0,
                self,
                "b_lead",
                f"small enough that the equilibrium ({self.s_star:g} m, {self.v_star:g} m/s) "
                f"lies in the robust barrier's safe set (there h_r = {margin:.3g} m)",
            )

    def replace(self, **changes) -> PlatoonConfig:
        """A copy with ``changes`` applied (and validated)."""
        return dataclasses.replace(self, **changes)

    @property
    def followers(self) -> tuple[int, ...]:
        """Indices of the HDVs behind the CAV (one CAV; :attr:`sub_platoons` for several)."""
        return tuple(range(self.cav + 1, self.n))

    @property
    def cav_positions(self) -> tuple[int, ...]:
        """Every CAV's index, front to back: ``cavs``, or ``(cav,)``."""
        return self.cavs or (self.cav,)

    @property
    def sub_platoons(self) -> tuple[tuple[int, int], ...]:
        """Per CAV ``(first, end)`` (:func:`sub_platoon_spans`)."""
        return sub_platoon_spans(self.n, self.cav_positions)


def sub_platoon_spans(n: int, cavs: tuple[int, ...]) -> tuple[tuple[int, int], ...]:
    """Per CAV of ``cavs`` (sorted) in a platoon of ``n``: ``(first, end)``, its sub-platoon
    the vehicles ``first .. end - 1``: its leader ``first``, the CAV ``first + 1`` and its
    followers, the HDVs up to the next CAV. The one home of that rule (the views, the
    identified drivers and the drawn CBFs read it)."""
    return tuple((c - 1, e) for c, e in zip(cavs, (*cavs[1:], n), strict=True))


def _check_cavs(pc: PlatoonConfig) -> None:
    """``cavs``: sorted, distinct integers in [1, n-1]; one CAV is stored as ``cav``."""
    cavs = pc.cavs
    if isinstance(cavs, list):
        object.__setattr__(pc, "cavs", cavs := tuple(cavs))
    require(isinstance(cavs, tuple), pc, "cavs", "a tuple of integer vehicle indices")
    ints = all(isinstance(c, int) and not isinstance(c, bool) for c in cavs)
    require(ints, pc, "cavs", "a tuple of integer vehicle indices")
    require(0 not in cavs, pc, "cavs", "CAV positions without the head (vehicle 0)")
    in_range = all(1 <= c <= pc.n - 1 for c in cavs)
    require(in_range, pc, "cavs", f"positions in [1, n-1] = [1, {pc.n - 1}]")
    require(len(set(cavs)) == len(cavs), pc, "cavs", "distinct positions (no duplicates)")
    require(list(cavs) == sorted(cavs), pc, "cavs", "sorted front to back")
    if cavs:  # the first CAV is ``cav``; one CAV is stored as ``cav`` alone
        object.__setattr__(pc, "cav", cavs[0])
    if len(cavs) == 1:
        object.__setattr__(pc, "cavs", ())


def require_one_cav(platoon: PlatoonConfig, what: str) -> None:
    """A one-line ``ValueError`` where ``what`` (a one-CAV analysis) is given a platoon
    with several CAVs, instead of reading its first CAV alone."""
    if platoon.cavs:
        raise ValueError(
            f"{what} handles one CAV; this platoon has CAVs {platoon.cavs} (several CAVs are "
            "trained and evaluated by jaxplatoon.multi, docs/multi.md)"
        )


def config_to_dict(config) -> dict:
    """A config dataclass (nested ones included) as plain JSON-ready values."""
    return dataclasses.asdict(config)


def flat_dict(d: dict, prefix: str = "") -> dict:
    """A nested dict (e.g. :func:`config_to_dict`'s) with dotted keys:
    ``{"platoon": {"tau": 0.3}}`` -> ``{"platoon.tau": 0.3}``."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_dict(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_from_dict(cls, data, where: str = "config"):
    """Rebuild the frozen dataclass ``cls`` from :func:`config_to_dict`'s output, recursively.

    Nested dataclasses are rebuilt from their dicts and lists become tuples; every class
    validates itself as it is built. A field whose metadata says ``optional`` (one added
    after files were written) may be missing and takes its default, or its metadata's
    ``missing`` value where the default has changed since (what such files meant). Any
    other missing key, an unknown key, a value of the wrong kind or an invalid value
    raises a ``ValueError`` naming ``where`` (e.g. the file) and the field, e.g.
    ``runs/x/config.json: TrainConfig.platoon.n: missing``.
    """
    import typing

    def build(cls, data, path):
        if not isinstance(data, dict):
            raise ValueError(f"{where}: {path} must be an object, got {data!r}")
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{where}: {path}.{unknown[0]}: unknown field")
        optional = {f.name for f in dataclasses.fields(cls) if f.metadata.get("optional")}
        missing = sorted(names - set(data) - optional)
        if missing:
            raise ValueError(f"{where}: {path}.{missing[0]}: missing")
        values = {  # an optional field missing from an old file: the value it meant then
            f.name: f.metadata["missing"]
            for f in dataclasses.fields(cls)
            if "missing" in f.metadata and f.name not in data
        }
        for name in names & set(data):
            value, kind = data[name], hints[name]
            if dataclasses.is_dataclass(kind):
                value = build(kind, value, f"{path}.{name}")
            elif typing.get_origin(kind) is tuple:
                if not isinstance(value, list | tuple):
                    raise ValueError(f"{where}: {path}.{name}: must be a list, got {value!r}")
                value = tuple(value)
            values[name] = value
        try:
            return cls(**values)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: {path}: {err}") from None

    return build(cls, data, cls.__name__)
