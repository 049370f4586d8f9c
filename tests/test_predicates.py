"""LIBERO predicate semantics at their thresholds (pure JAX, no simulation)."""

import jax.numpy as jnp
import numpy as np

from envs_mjx import predicates as P

EYE = jnp.eye(3)[None]
SIZE = jnp.array([0.06, 0.06, 0.07])
CENTRE = jnp.array([[0.0, 0.26, 0.07]])


def pos(x, y, z):
    return jnp.array([[x, y, z]])


def test_in_holds_inside_and_fails_just_outside_each_face():
    assert P.in_box(pos(0.0, 0.26, 0.07), CENTRE, EYE, SIZE)[0]
    assert P.in_box(pos(0.059, 0.26, 0.07), CENTRE, EYE, SIZE)[0]
    assert not P.in_box(pos(0.061, 0.26, 0.07), CENTRE, EYE, SIZE)[0]
    assert not P.in_box(pos(0.0, 0.26 - 0.061, 0.07), CENTRE, EYE, SIZE)[0]
    assert not P.in_box(pos(0.0, 0.26, 0.07 + 0.071), CENTRE, EYE, SIZE)[0]


def test_in_extends_the_lower_bound_by_1cm():
    bottom = 0.07 - 0.07
    assert P.in_box(pos(0.0, 0.26, bottom - 0.009), CENTRE, EYE, SIZE)[0]
    assert not P.in_box(pos(0.0, 0.26, bottom - 0.011), CENTRE, EYE, SIZE)[0]


def test_in_uses_the_rotated_extent():
    c, s = np.cos(np.pi / 2), np.sin(np.pi / 2)
    rz = jnp.array([[[c, -s, 0], [s, c, 0], [0, 0, 1]]])
    size = jnp.array([0.10, 0.02, 0.05])
    centre = jnp.zeros((1, 3))
    assert P.in_box(pos(0.0, 0.09, 0.0), centre, rz, size)[0]  # long axis now along y
    assert not P.in_box(pos(0.09, 0.0, 0.0), centre, rz, size)[0]


def test_on_object_thresholds():
    plate = pos(0.0, 0.0, 0.90)
    touch = jnp.array([True])
    assert P.on_object(pos(0.029, 0.0, 0.93), plate, touch)[0]
    assert not P.on_object(pos(0.031, 0.0, 0.93), plate, touch)[0]  # horizontal distance >= 0.03
    assert not P.on_object(pos(0.0, 0.0, 0.93), plate, jnp.array([False]))[0]  # needs contact
    assert not P.on_object(pos(0.0, 0.0, 0.89), plate, touch)[0]  # plate above the bowl


def test_on_site_under_test_thresholds():
    size = jnp.array([0.075, 0.075, 0.0025])
    site = pos(0.0, 0.0, 0.93)
    touch = jnp.array([True])
    lo, hi = 0.0025 - P.UNDER_Z_LO, 0.0025 + P.UNDER_Z_HI
    assert P.on_site(pos(0.0, 0.0, 0.93 + lo + 0.001), site, EYE, size, touch)[0]
    assert not P.on_site(pos(0.0, 0.0, 0.93 + lo - 0.001), site, EYE, size, touch)[0]
    assert not P.on_site(pos(0.0, 0.0, 0.93 + hi + 0.001), site, EYE, size, touch)[0]
    assert not P.on_site(pos(0.076, 0.0, 0.95), site, EYE, size, touch)[0]
    assert not P.on_site(pos(0.0, 0.0, 0.95), site, EYE, size, jnp.array([False]))[0]
