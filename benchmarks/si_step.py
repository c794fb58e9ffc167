"""The SI step against its floor: one Adam step of the learned driver model (a 3 -> 100 ->
50 -> 1 tanh MLP plus the linear physics part, batch 256 from the replay buffer) per
identified vehicle, in the layouts that compute the same thing, beside the time of its
matrix products alone (the GEMM floor of its shapes) and a large GEMM's rate.

Each layout runs ``STEPS`` steps in one ``fori_loop`` (best of 3). Where it uses 2 devices,
each step ends with the devices' predictions gathered on all of them, as the rollout needs
every vehicle's estimate before its next step (the synchronisation a real split pays).

Run: ``python benchmarks/si_step.py`` (it starts itself with 2 host devices).
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_NUM_CPU_DEVICES", "2")  # before JAX starts

import time

import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, save
from jax.sharding import Mesh, PartitionSpec

from jaxplatoon.si import learned

STEPS = 200
CFG = learned.LearnedSIConfig()
S_STAR, V_STAR = 20.0, 15.0
VEHICLES = 3


def models(n: int, key=jax.random.key(0)):
    """``n`` models with full replay buffers (transitions from a random platoon state)."""

    def one(k):
        k1, k2 = jax.random.split(k)
        m = learned.init(k1, CFG)
        x = jax.random.normal(k2, (CFG.buffer, 3)) * jnp.array([2.0, 1.0, 1.0])
        x = x + jnp.array([S_STAR, V_STAR, V_STAR])
        y = 0.5 * (x[:, 0] - S_STAR) - 0.3 * (x[:, 1] - x[:, 2])
        return learned.observe(m, x, y)

    return jax.vmap(one)(jax.random.split(key, n))


def step_one(key, model):
    return learned.update(key, model, CFG, S_STAR, V_STAR)[0]


def vmapped(ms, key):
    return jax.vmap(step_one)(jax.random.split(key, ms.steps.shape[0]), ms)


def unrolled(ms, key):
    n = ms.steps.shape[0]
    keys = jax.random.split(key, n)
    out = [step_one(keys[i], jax.tree.map(lambda x, i=i: x[i], ms)) for i in range(n)]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *out)


def loop(step):
    """``STEPS`` steps of ``step(models, key)`` in one compiled loop."""

    def run(ms, key):
        def body(i, ms):
            return step(ms, jax.random.fold_in(key, i))

        return jax.lax.fori_loop(0, STEPS, body, ms)

    return jax.jit(run)


def vehicle_parallel(mesh, step):
    """The models split over the devices, each device stepping its own by ``step``; every step the
    predictions on one point are all-gathered and feed the next step's key, so no device
    runs ahead (as the rollout's next step needs every estimate)."""
    x0 = jnp.array([[S_STAR, V_STAR, V_STAR]])

    def local(ms, key):
        def body(i, carry):
            ms, salt = carry
            k = jax.random.fold_in(jax.random.fold_in(key, i), jax.lax.axis_index("v"))
            ms = step(ms, k)
            pred = jax.vmap(lambda m: learned.predict(m.weights, x0, CFG, S_STAR, V_STAR))(ms)
            everyone = jax.lax.all_gather(pred, "v")
            return ms, salt + jnp.sum(everyone)

        return jax.lax.fori_loop(0, STEPS, body, (ms, jnp.float32(0)))[0]

    return jax.jit(
        jax.shard_map(
            local,
            mesh=mesh,
            in_specs=(PartitionSpec("v"), PartitionSpec()),
            out_specs=PartitionSpec("v"),
            check_vma=False,
        )
    )


def constrained(mesh):
    """As ``train`` splits the models (:func:`jaxplatoon.ppo.sharding.model_sharding`): the
    vmapped step with the models' axis constrained to the devices (XLA pads 3 to 2 each),
    the predictions gathered every step."""
    from jax.sharding import NamedSharding

    split, whole = NamedSharding(mesh, PartitionSpec("v")), NamedSharding(mesh, PartitionSpec())
    x0 = jnp.array([[S_STAR, V_STAR, V_STAR]])

    def run(ms, key):
        def body(i, carry):
            ms, salt = carry
            k = jax.random.fold_in(key, i + (salt * 0).astype(jnp.int32))
            ms = jax.lax.with_sharding_constraint(vmapped(ms, k), split)
            pred = jax.vmap(lambda m: learned.predict(m.weights, x0, CFG, S_STAR, V_STAR))(ms)
            return ms, salt + jnp.sum(jax.lax.with_sharding_constraint(pred, whole))

        return jax.lax.fori_loop(0, STEPS, body, (ms, jnp.float32(0)))[0]

    return jax.jit(run)


def matmul_floor(n: int):
    """The matrix products of ``n`` models' steps alone: forward (x W), backward (dy W' and
    x' dy) for each layer, at batch 256, in a loop that keeps them live."""
    dims = [3, *CFG.hidden, 1]
    ws = [jnp.full((n, a, b), 0.01, jnp.float32) for a, b in zip(dims[:-1], dims[1:], strict=True)]
    x = jnp.ones((n, CFG.batch, 3), jnp.float32)

    def body(i, acc):
        h, hs = x + acc * 1e-9, []
        for w in ws:
            hs.append(h)
            h = jnp.einsum("nbi,nio->nbo", h, w)
        g = h
        total = jnp.float32(0)
        for w, hin in zip(ws[::-1], hs[::-1], strict=True):
            total = total + jnp.sum(jnp.einsum("nbi,nbo->nio", hin, g))
            g = jnp.einsum("nbo,nio->nbi", g, w)
        return acc + total + jnp.sum(g)

    return jax.jit(lambda: jax.lax.fori_loop(0, STEPS, body, jnp.float32(0)))


def flops(n: int) -> float:
    """Multiply-adds x 2 of the products above, per step."""
    dims = [3, *CFG.hidden, 1]
    per = sum(a * b for a, b in zip(dims[:-1], dims[1:], strict=True)) * CFG.batch * 2
    return 3 * per * n  # forward, and two products per layer backward


def best(fn, *args) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return min(times) / STEPS


def gemm_rate() -> float:
    a = jnp.ones((2048, 512), jnp.float32)
    b = jnp.ones((512, 512), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    t = best(lambda: [f(a, b) for _ in range(STEPS)][-1])
    return 2 * 2048 * 512 * 512 / t


def main():
    mesh = Mesh(np.array(jax.devices()[:2]), ("v",))
    key = jax.random.key(1)
    rows = []

    def row(layout, devices, n, seconds, note=""):
        r = {
            "layout": layout,
            "devices": devices,
            "models": n,
            "us_per_step": seconds * 1e6,
            "gflop_per_s": flops(n) / seconds / 1e9,
            "note": note,
        }
        rows.append(r)
        print(r, flush=True)

    three = models(VEHICLES)
    row("1 vehicle", 1, 1, best(loop(vmapped), models(1), key))
    row("3 vehicles, vmapped (the trainer's)", 1, 3, best(loop(vmapped), three, key))
    row("3 vehicles, unrolled", 1, 3, best(loop(unrolled), three, key))
    on_all = jax.device_put(three, jax.sharding.NamedSharding(mesh, PartitionSpec()))
    row(
        "3 vehicles over 2 devices, vmapped, XLA-padded (as train splits them)",
        2, 3, best(constrained(mesh), on_all, key),
    )  # fmt: skip
    padded = models(4)  # 3 vehicles + 1 copy: 2 per device
    on_mesh = jax.device_put(padded, jax.sharding.NamedSharding(mesh, PartitionSpec("v")))
    row(
        "3 vehicles over 2 devices, unrolled 2 each (shard_map, padded), gathered every step",
        2, 3, best(vehicle_parallel(mesh, unrolled), on_mesh, key),
    )  # fmt: skip
    eight = models(8 * VEHICLES)
    row("8 seeds x 3 vehicles, vmapped", 1, 24, best(loop(vmapped), eight, key))
    on_mesh = jax.device_put(eight, jax.sharding.NamedSharding(mesh, PartitionSpec("v")))
    row(
        "8 seeds x 3 vehicles, seeds over 2 devices, gathered every step",
        2, 24, best(vehicle_parallel(mesh, vmapped), on_mesh, key),
    )  # fmt: skip
    floor3 = best(matmul_floor(3))
    row("GEMM floor: the matrix products of 3 vehicles alone", 1, 3, floor3)
    rate = gemm_rate()
    row(
        "GEMM floor at the large-GEMM rate", 1, 3, flops(3) / rate,
        f"2048x512x512 GEMM: {rate / 1e9:.0f} GFLOP/s",
    )  # fmt: skip
    base = rows[1]["us_per_step"]
    for r in rows:
        r["ratio_to_trainer"] = base / r["us_per_step"]
    save(
        "si_step", machine(), rows,
        ["layout", "devices", "models", "us_per_step", "gflop_per_s", "ratio_to_trainer", "note"],
        notes=(
            f"One SI Adam step per model (batch {CFG.batch}, MLP 3-{CFG.hidden[0]}-"
            f"{CFG.hidden[1]}-1), {STEPS} steps in a fori_loop, best of 3; gflop_per_s counts "
            "the matrix products only; ratio_to_trainer = the trainer's layout's time / "
            "this one's."
        ),
    )  # fmt: skip


if __name__ == "__main__":
    main()
