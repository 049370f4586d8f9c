"""LIBERO's observations of the port's LIBERO scenes, batched and jittable.

    tables = libero_obs.tables(model, objects)            # once per scene (host side)
    obs = libero_obs.observe(tables, d)                   # {name: (..., k)}, LIBERO's names
    state = libero_obs.openpi_state(obs)                  # (..., 8) openpi's observation/state
    renderer = libero_obs.Renderer(model, nworld=1)       # once per scene and batch size
    frames = renderer(mx, d)                              # {"agentview": (N, 256, 256, 3) uint8, ...}

`observe` reads robosuite's sensors straight from the data, as robosuite does
(``robot0_eef_pos`` = ``site_xpos`` of ``gripper0_grip_site``, ``robot0_eef_quat`` = ``xquat`` of
``robot0_right_hand`` as xyzw, ``robot0_gripper_qpos`` / ``robot0_joint_pos`` = ``qpos`` of the
finger / arm joints, ``<object>_pos`` / ``_quat`` = ``xpos`` / ``xquat`` of the object's root body
``<object>_main``). It computes no kinematics: given the data as ``mjx.step`` leaves it (poses of the
qpos before that step's integration, qpos after it) it returns what robosuite samples after the same
``mj_step`` (see ``envs_mjx.replay`` for which substep LIBERO observes). Works on one world's data
or a batch (any leading axes).

`Renderer` renders LIBERO's two 256 px views with MJX-Warp's batch renderer as robosuite's
offscreen OpenGL renders them (measured against the original, docs in ``envs_mjx.replay``):

- only visual geoms (robosuite's group 1; collision geoms, group 0, are hidden): the render
  context's ``enabled_geom_groups``;
- textures marked sRGB (``tex_colorspace``; LIBERO's floors and some objects) are linearised
  before upload, as OpenGL's sRGB texture formats do when MuJoCo's classic renderer samples them
  (the frame buffer is not sRGB, so nothing re-encodes them): without it the floor renders ~40 of
  255 brighter and washed out;
- MuJoCo's lights and headlight, Phong specular with shininess x 128, no shadows (LIBERO's lights
  have ``castshadow="false"``), no skybox (agentview and the wrist camera never see the sky);
- OpenGL's ``GL_MODULATE`` multiplies the specular term by the texture too (``render_model``: on
  average, by the texture's mean texel). One difference stays: fixed-function OpenGL clamps the
  lit colour to 1 before it multiplies it by the texel, MJX-Warp only the product. Where lights,
  headlight and specular sum past 1 (LIBERO's table seen by the wrist camera looking straight
  down: 1.04-1.25), the port's table is up to ~40 of 255 brighter (the remaining wrist-frame error
  at the end of LIBERO-Spatial's grasps); no model or render-context setting changes that order;
- 2 x 2 supersampling for LIBERO's 4x multisampled offscreen buffer (``vis.quality.offsamples``).

Frames come back in LIBERO's raw orientation (OpenGL's read-back, bottom row first); ``upright``
flips them (row 0 at the top, what ``envs_mjx.images.openpi_image`` takes).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx import rotations

__all__ = ["ObsConfig", "ObsTables", "Renderer", "observe", "openpi_state", "render_model", "tables", "upright"]

XYZW = np.array([1, 2, 3, 0])  # MuJoCo's wxyz -> robosuite's xyzw
SRGB = int(mujoco.mjtColorSpace.mjCOLORSPACE_SRGB)


@dataclasses.dataclass(frozen=True)
class ObsConfig:
    """What LIBERO observes (robosuite 1.4's Panda sensors, ``OffScreenRenderEnv`` at openpi's 256 px)."""

    eef_site: str = "gripper0_grip_site"  # robot0_eef_pos
    eef_body: str = "robot0_right_hand"  # robot0_eef_quat: the hand body's frame, not the site's
    finger_joints: tuple[str, ...] = ("gripper0_finger_joint1", "gripper0_finger_joint2")
    arm_joints: tuple[str, ...] = tuple(f"robot0_joint{i}" for i in range(1, 8))
    cameras: tuple[str, ...] = ("agentview", "robot0_eye_in_hand")
    resolution: int = 256  # px, openpi's LIBERO_ENV_RESOLUTION
    visual_groups: tuple[int, ...] = (1,)  # robosuite: visual geoms group 1, collision geoms group 0
    samples_per_pixel: int = 2  # per axis: 2 x 2 = LIBERO's 4x MSAA; 1 renders 4x faster, RMSE +2.5


class ObsTables(NamedTuple):
    """Indices of the observed quantities in one compiled scene (static: close over them in jit)."""

    eef_site: int
    eef_body: int
    finger_qpos: np.ndarray  # (2,) qpos addresses
    arm_qpos: np.ndarray  # (7,)
    objects: tuple[str, ...]  # LIBERO's object names, its order
    object_bodies: np.ndarray  # (K,) root body ids (``<object>_main``)


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str, what: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise ValueError(f"the model has no {what} {name!r}: it is not one of LIBERO's scenes (robosuite's Panda)")
    return i


def tables(model: mujoco.MjModel, objects: Sequence[str], cfg: ObsConfig = ObsConfig()) -> ObsTables:
    """:class:`ObsTables` of a LIBERO scene whose movable objects are ``objects`` (LIBERO's names);
    ValueError naming what the model lacks."""
    joint = mujoco.mjtObj.mjOBJ_JOINT
    qpos = lambda names: np.array([model.jnt_qposadr[_id(model, joint, n, "joint")] for n in names])  # noqa: E731
    bodies = [_id(model, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main", "object root body") for name in objects]
    return ObsTables(
        eef_site=_id(model, mujoco.mjtObj.mjOBJ_SITE, cfg.eef_site, "site"),
        eef_body=_id(model, mujoco.mjtObj.mjOBJ_BODY, cfg.eef_body, "body"),
        finger_qpos=qpos(cfg.finger_joints),
        arm_qpos=qpos(cfg.arm_joints),
        objects=tuple(objects),
        object_bodies=np.array(bodies, dtype=np.int64),
    )


def observe(t: ObsTables, d) -> dict[str, jax.Array]:
    """LIBERO's proprioceptive and object observations from MJX data ``d`` (one world or a batch):
    robot0_eef_pos (..., 3) [m, world], robot0_eef_quat (..., 4) [xyzw], robot0_gripper_qpos
    (..., 2) [m], robot0_joint_pos (..., 7) [rad], <object>_pos (..., 3) [m], <object>_quat (..., 4)
    [xyzw], read from the data as it is (no kinematics: see the module docstring)."""
    out = {
        "robot0_eef_pos": d.site_xpos[..., t.eef_site, :],
        "robot0_eef_quat": d.xquat[..., t.eef_body, :][..., XYZW],
        "robot0_gripper_qpos": d.qpos[..., t.finger_qpos],
        "robot0_joint_pos": d.qpos[..., t.arm_qpos],
    }
    pos, quat = d.xpos[..., t.object_bodies, :], d.xquat[..., t.object_bodies, :]
    for k, name in enumerate(t.objects):
        out[f"{name}_pos"] = pos[..., k, :]
        out[f"{name}_quat"] = quat[..., k, :][..., XYZW]
    return out


def openpi_state(obs: Mapping[str, jax.Array]) -> jax.Array:
    """(..., 8) openpi's LIBERO ``observation/state``: eef position, the axis-angle of
    ``robot0_eef_quat`` as openpi's ``_quat2axisangle`` computes it (no sign flip: a quaternion with
    w < 0 gives the long way round, as openpi sends it), gripper qpos."""
    quat_wxyz = obs["robot0_eef_quat"][..., jnp.array([3, 0, 1, 2])]
    aa = rotations.quat_to_axisangle(quat_wxyz)
    return jnp.concatenate([obs["robot0_eef_pos"], aa, obs["robot0_gripper_qpos"]], axis=-1)


def _flat_specular(model: mujoco.MjModel, mat: int) -> float:
    """OpenGL's specular term of material ``mat`` when its shininess is 0: pow(n.h, 0) = 1, so each
    light facing the surface adds specular x its specular colour x its spot attenuation, whatever
    the view (MJX-Warp's Phong skips exponent 0). Estimated at the mean position of the visual
    geoms using it (static fixtures in LIBERO: the table), headlight included."""
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    geoms = np.flatnonzero(model.geom_matid == mat)
    x = d.geom_xpos[geoms].mean(axis=0)
    total = float(np.mean(model.vis.headlight.specular)) if model.vis.headlight.active else 0.0
    for i in np.flatnonzero(model.light_active):
        if model.light_type[i] == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL:
            att = 1.0
        else:
            ray = (x - d.light_xpos[i]) / np.linalg.norm(x - d.light_xpos[i])
            cos = float(ray @ d.light_xdir[i])
            att = cos ** model.light_exponent[i] if cos >= np.cos(np.radians(model.light_cutoff[i])) else 0.0
        total += float(np.mean(model.light_specular[i])) * att
    return float(model.mat_specular[mat]) * total


def _texels(model: mujoco.MjModel, tex: int) -> np.ndarray:
    """(texels, nchannel) uint8 view of texture ``tex``'s data in ``model``."""
    start, nchannel = int(model.tex_adr[tex]), int(model.tex_nchannel[tex])
    size = int(model.tex_width[tex]) * int(model.tex_height[tex]) * nchannel
    return model.tex_data[start : start + size].reshape(-1, nchannel)


def render_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``model`` for MJX-Warp's renderer to render as MuJoCo's OpenGL does (the physics
    model is left alone). OpenGL's GL_MODULATE multiplies the whole lit colour, specular included,
    by the texel (MuJoCo keeps the fixed-function default ``GL_SINGLE_COLOR``); MJX-Warp multiplies
    ambient, diffuse and emission by it and adds the specular term after. So:

    - sRGB textures hold linear values (OpenGL's sRGB sampling, done once on the host: see the
      module docstring);
    - materials with shininess 0 carry OpenGL's constant specular term (:func:`_flat_specular`) as
      emission, which the renderer multiplies by the texture (LIBERO's table: 0.2 x 0.67, ~+30 of
      255 on the table top);
    - textured materials with shininess > 0 have their specular scaled by their texture's mean
      texel (mean of the RGB channels, as sampled): the modulated highlight on average, exact per
      texel only for a flat texture. Without it LIBERO's dark wood (mean texel 0.18) and black
      bowls (0.23) shine ~5x too bright, most of all in the wrist view a few cm from them.
    """
    out = copy.copy(model)
    for t in np.flatnonzero(out.tex_colorspace == SRGB):
        c = _texels(out, t).astype(np.float64) / 255.0
        linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)  # the sRGB transfer function
        _texels(out, t)[:] = np.round(linear * 255.0).astype(np.uint8)
    rgb = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)  # the texture both renderers sample for colour
    for mat in range(out.nmat):
        if out.mat_specular[mat] == 0 or not (out.geom_matid == mat).any():
            continue
        if out.mat_shininess[mat] == 0:
            out.mat_emission[mat] += _flat_specular(model, mat)
            out.mat_specular[mat] = 0.0
        elif out.mat_texid[mat, rgb] >= 0:
            out.mat_specular[mat] *= float(_texels(out, out.mat_texid[mat, rgb])[:, :3].mean()) / 255.0
    return out


def upright(frames: jax.Array) -> jax.Array:
    """(..., H, W, 3) raw (bottom row first) <-> upright (row 0 at the top): its own inverse."""
    return frames[..., ::-1, :, :]


class Renderer:
    """LIBERO's camera views of ``nworld`` worlds of one scene at once (see the module docstring).

    ``renderer(mx, d)`` with batched data ``d`` (nworld, ...) whose poses are current (forwarded, or
    as ``mjx.step`` left them) -> {camera: (nworld, res, res, 3) uint8}, raw orientation. Jitted;
    the first call compiles the render kernel (~10 s on CPU).
    """

    def __init__(self, model: mujoco.MjModel, nworld: int = 1, cfg: ObsConfig = ObsConfig()):
        self.cfg, self.nworld = cfg, nworld
        cam_ids = [_id(model, mujoco.mjtObj.mjOBJ_CAMERA, c, "camera") for c in cfg.cameras]
        shaded = render_model(model)
        # Textures reach the kernel through the context, material terms through the model.
        self._materials = {
            "mat_emission": jnp.asarray(shaded.mat_emission),
            "mat_specular": jnp.asarray(shaded.mat_specular),
        }
        self.context = mjx.create_render_context(
            shaded,
            nworld=nworld,
            cam_res=(cfg.resolution, cfg.resolution),
            cam_active=cam_ids,  # get_rgb's index is then the position in cfg.cameras
            render_rgb=True,
            render_depth=False,
            use_textures=True,
            use_shadows=False,
            enabled_geom_groups=list(cfg.visual_groups),
            samples_per_pixel=cfg.samples_per_pixel,
        )
        self._render = jax.jit(self._frames)

    def _frames(self, mx, d, rc) -> jax.Array:
        mx = mx.replace(**{k: v.astype(getattr(mx, k).dtype) for k, v in self._materials.items()})

        def one(d):
            d = mjx.refit_bvh(mx, d, rc)
            pixels, _, _ = mjx.render(mx, d, rc)
            return jnp.stack([mjx.get_rgb(rc, i, pixels) for i in range(len(self.cfg.cameras))])

        img = jax.vmap(one)(d)  # (N, C, H, W, 3) float in [0, 1], upright
        return upright(jnp.clip(img * 255.0 + 0.5, 0, 255).astype(jnp.uint8))

    def __call__(self, mx, d) -> dict[str, jax.Array]:
        n = d.qpos.shape[0] if d.qpos.ndim == 2 else None
        if n != self.nworld:
            raise ValueError(f"data holds {n} worlds (qpos {d.qpos.shape}); this renderer was made for {self.nworld}")
        img = self._render(mx, d, self.context.pytree())
        return {c: img[:, i] for i, c in enumerate(self.cfg.cameras)}
