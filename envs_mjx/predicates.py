"""LIBERO's goal predicates in JAX, batched over worlds (shapes for a batch of N).

Semantics follow LIBERO's `object_states` (positions are body origins):

- In(A, site): A inside the site's box, whose world half-extent is |R_site| @ size, with the lower
  z bound extended by IN_Z_MARGIN; strict inequalities.
- On(A, B) for an object B: B not above A, A and B in contact, horizontal distance < ON_XY_DIST.
- On(A, site) for a site of an object or fixture (LIBERO's `under` test): A's offset d from the
  site centre, in the site frame, has size_z - UNDER_Z_LO < d_z < size_z + UNDER_Z_HI and
  |d_x| < size_x, |d_y| < size_y, and A touches the site's owner.
"""

from __future__ import annotations

import jax.numpy as jnp

IN_Z_MARGIN = 0.01  # m, LIBERO extends the region's lower z bound by this
ON_XY_DIST = 0.03  # m, LIBERO's horizontal tolerance for On(object, object)
UNDER_Z_LO = 0.005  # m
UNDER_Z_HI = 0.10  # m


def in_box(pos, site_pos, site_mat, size):
    """pos (N, 3) inside a site box (site_pos (N, 3), site_mat (N, 3, 3), size (3,)) -> (N,) bool."""
    half = jnp.einsum("nij,j->ni", jnp.abs(site_mat), size)
    lo = site_pos - half
    lo = lo.at[:, 2].add(-IN_Z_MARGIN)
    hi = site_pos + half
    return jnp.all((pos > lo) & (pos < hi), axis=-1)


def on_object(pos_a, pos_b, touching):
    """(N, 3), (N, 3), (N,) bool -> (N,) bool."""
    return (
        (pos_b[:, 2] <= pos_a[:, 2]) & touching & (jnp.linalg.norm(pos_a[:, :2] - pos_b[:, :2], axis=-1) < ON_XY_DIST)
    )


def on_site(pos, site_pos, site_mat, size, touching):
    """LIBERO's `under`-based On for a site (of an object or fixture) -> (N,) bool."""
    d = jnp.einsum("nji,nj->ni", site_mat, pos - site_pos)  # site-frame offset
    z_ok = (d[:, 2] > size[2] - UNDER_Z_LO) & (d[:, 2] < size[2] + UNDER_Z_HI)
    xy_ok = (jnp.abs(d[:, 0]) < size[0]) & (jnp.abs(d[:, 1]) < size[1])
    return z_ok & xy_ok & touching


def evaluate(env, state, name: str, args: tuple[str, ...]):
    """One BDDL predicate over the batch -> (N,) bool."""
    scene, m, d = env.scene, env.mj_model, state.data
    tb = env.tables
    track = list(scene.movable) + list(scene.fixtures)

    def pos_of(inst):
        return d.xpos[:, m.body(inst).id]

    def site(name):
        sid = m.site(name).id
        return d.site_xpos[:, sid], d.site_xmat[:, sid], jnp.asarray(m.site_size[sid])

    if name == "in":
        a, region = args
        return in_box(pos_of(a), *site(region))
    if name == "on":
        a, b = args
        touching = env.touching(d)
        if b in scene.infos:
            return on_object(pos_of(a), pos_of(b), touching[:, track.index(a), track.index(b)])
        owner = tb.site_local[b].owner if b in tb.site_local else None
        if owner is None:  # an arena region: In with LIBERO's margin on the thin surface site
            p, r, s = site(b)
            return in_box(pos_of(a), p, r, s + jnp.array([0.0, 0.0, 0.1]))
        return on_site(pos_of(a), *site(b), touching[:, track.index(a), track.index(owner)])
    raise NotImplementedError(f"goal predicate {name!r} is not implemented for these suites")


def goal_satisfied(env, state):
    """(N,) bool: every predicate of the task's goal conjunction holds."""
    ok = None
    for p in env.scene.task.goal:
        v = evaluate(env, state, p.name, p.args)
        ok = v if ok is None else ok & v
    return ok
