"""envs_mjx.warp_graphs: bounding the CUDA graphs MJX-Warp's FFI callables keep."""

import types

import jax
import jax.numpy as jnp
import mujoco
import pytest
from mujoco import mjx
from mujoco.mjx.warp import ffi

from envs_mjx import warp_graphs


def test_cap_bounds_every_registered_callable(monkeypatch):
    fakes = {k: types.SimpleNamespace(graph_cache_max=32) for k in "abc"}
    monkeypatch.setattr(ffi, "_JAX_CALLABLE_VARIADIC_TUPLE_REGISTRY", fakes)
    assert warp_graphs.cap(3) == 3
    assert [f.graph_cache_max for f in fakes.values()] == [3, 3, 3]


def test_cap_needs_room_for_a_graph():
    with pytest.raises(ValueError, match="one graph at least"):
        warp_graphs.cap(0)


@pytest.mark.slow
def test_tracing_a_step_registers_callables_that_cap_reaches():
    """Guards the private registry cap() reads: if MuJoCo renames it, cap() would bound nothing."""
    m = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><geom type='plane' size='1 1 .1'/>"
        "<body pos='0 0 .2'><freejoint/><geom type='box' size='.05 .05 .05'/></body></worldbody></mujoco>"
    )
    mx = mjx.put_model(m, impl="warp")

    def run(qpos):
        d = mjx.make_data(m, impl="warp", naconmax=8, njmax=32)
        return mjx.step(mx, d.replace(qpos=qpos)).qpos

    jax.jit(run).lower(jnp.asarray(m.qpos0, jnp.float32))
    assert warp_graphs.cap(2) > 0
    assert all(c.graph_cache_max == 2 for c in ffi._JAX_CALLABLE_VARIADIC_TUPLE_REGISTRY.values())
