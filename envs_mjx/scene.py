"""BDDL task spec -> MuJoCo scene (`mujoco.MjSpec` -> `MjModel`), laid out as LIBERO lays it out.

World frame = robosuite's. Per problem class (from LIBERO's problem files):

- floor (LIBERO-Object): floor plane at z = 0, `OnTheGroundPanda` with link0 at (-0.6, 0, 0).
- tabletop (LIBERO-Spatial): table 1.0 x 1.2 m with its top at z = 0.90, `MountedPanda` with link0
  at (-0.66, 0, 0.912) on a pedestal.

BDDL region ranges are relative to the workspace offset, whose xy is zero in both classes, so a
region's (x, y) is world (x, y). Arena regions become thin box sites on the surface; object regions
(`basket_1_contain_region`, `wooden_cabinet_1_top_region` ...) are sites the object builders add.
Fixtures are mocap bodies, so their sampled pose lives in `mjx.Data` and can differ per world;
objects are free bodies. `placement_plan` turns the BDDL init predicates into the steps that
`envs_mjx.env.reset` samples.
"""

from __future__ import annotations

import dataclasses

import mujoco

from envs_mjx import objects, robot
from envs_mjx.bddl import Predicate, ProblemClass, TaskSpec


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where the arena, robot and agent-view camera are for one problem class (LIBERO's numbers)."""

    surface_z: float  # m, height of the support surface (floor or table top)
    robot_base: tuple[float, float, float]  # m, link0 in world
    agentview_pos: tuple[float, float, float]
    agentview_quat: tuple[float, float, float, float]  # wxyz
    table: bool


LAYOUTS = {
    ProblemClass.FLOOR: Layout(
        0.0, (-0.6, 0.0, 0.0), (0.89658, 0.0, 0.65), (0.61822, 0.34323, 0.34323, 0.61822), table=False
    ),
    ProblemClass.TABLETOP: Layout(
        0.90, (-0.66, 0.0, 0.912), (0.65861, 0.0, 1.61035), (0.63802, 0.30485, 0.30485, 0.63802), table=True
    ),
}
TABLE_HALF = (0.5, 0.6, 0.025)  # m, LIBERO's table_full_size / 2
ARENA_CATEGORIES = {"floor", "table"}  # fixtures that are the arena itself


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    timestep: float = 0.005  # s; 10 substeps per 20 Hz control step (LIBERO: 2 ms x 25)
    substeps: int = 10
    solver_iterations: int = 8
    ls_iterations: int = 24
    controller: robot.ControllerConfig = robot.ControllerConfig()


@dataclasses.dataclass(frozen=True)
class Placement:
    """One init predicate, resolved to what reset samples.

    kind: "region" (uniform xy in an arena region, on the surface), "site" (uniform in a site's
      footprint, on its top face), "stack" (on another object's top), "inside" (centred in a site, toward the open end if it is a drawer,
      resting on its floor), "joint" (a drawer joint sampled in [lo, hi]).
    """

    kind: str
    name: str  # the instance placed, or the joint name for "joint"
    lo: tuple[float, ...] = ()  # region: (x_min, y_min); joint: (q_lo,)
    hi: tuple[float, ...] = ()
    yaw: tuple[float, float] = (0.0, 0.0)  # rad, fixtures only
    ref: str = ""  # site or object the placement is relative to


@dataclasses.dataclass(frozen=True)
class Scene:
    task: TaskSpec
    layout: Layout
    config: SceneConfig
    model: mujoco.MjModel
    infos: dict[str, objects.ObjectInfo]  # instance -> info (objects and non-arena fixtures)
    movable: tuple[str, ...]  # free-body instances, in qpos order
    fixtures: tuple[str, ...]  # mocap fixture instances
    plan: tuple[Placement, ...]
    target: str  # goal's first argument: the object to move
    goal: str  # goal's second argument: an object or a region/site full name

    @property
    def goal_owner(self) -> str | None:
        """The object or fixture the goal belongs to (the goal itself, or the owner of a goal
        site such as `basket_1_contain_region`); None for an arena region."""
        if self.goal in self.infos:
            return self.goal
        for inst, info in self.infos.items():
            if self.goal in (f"{inst}_{s}" for s in info.sites):
                return inst
        return None

    def body_id(self, name: str) -> int:
        return self.model.body(name).id

    def site_id(self, name: str) -> int:
        return self.model.site(name).id


def _arena(spec: mujoco.MjSpec, layout: Layout) -> None:
    g = mujoco.mjtGeom
    wb = spec.worldbody
    wb.add_light(pos=[0, 0, 3.0], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, diffuse=[0.7, 0.7, 0.7])
    wb.add_light(
        pos=[1.5, 0, 2.5], dir=[-1, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, diffuse=[0.3, 0.3, 0.3]
    )
    floor_rgba = (0.77, 0.73, 0.69, 1)
    wb.add_geom(name="floor", type=g.mjGEOM_PLANE, size=[3, 3, 0.1], rgba=floor_rgba, friction=list(objects.FRICTION))
    wall = (0.87, 0.86, 0.83, 1)
    wb.add_geom(type=g.mjGEOM_BOX, size=[0.01, 3, 1.5], pos=[-1.6, 0, 1.5], rgba=wall, **objects.VISUAL)
    wb.add_geom(type=g.mjGEOM_BOX, size=[3, 0.01, 1.5], pos=[0, 2.0, 1.5], rgba=wall, **objects.VISUAL)
    wb.add_geom(type=g.mjGEOM_BOX, size=[3, 0.01, 1.5], pos=[0, -2.0, 1.5], rgba=wall, **objects.VISUAL)
    if layout.table:
        hx, hy, hz = TABLE_HALF
        top = layout.surface_z
        wb.add_geom(
            name="table_top",
            type=g.mjGEOM_BOX,
            size=[hx, hy, hz],
            pos=[0, 0, top - hz],
            rgba=(0.78, 0.71, 0.63, 1),
            friction=[0.6, 0.005, 0.0001],
        )
        for sx in (-1, 1):
            for sy in (-1, 1):
                wb.add_geom(
                    type=g.mjGEOM_CYLINDER,
                    size=[0.025, (top - 2 * hz) / 2, 0],
                    pos=[sx * 0.4, sy * 0.5, (top - 2 * hz) / 2],
                    rgba=(0.5, 0.45, 0.4, 1),
                    **objects.VISUAL,
                )
        bx, by, bz = layout.robot_base
        wb.add_geom(
            type=g.mjGEOM_CYLINDER,
            size=[0.12, bz / 2, 0],
            pos=[bx, by, bz / 2],
            rgba=(0.2, 0.2, 0.2, 1),
            **objects.VISUAL,
        )  # robot pedestal (RethinkMount)
    wb.add_camera(name="agentview", pos=list(layout.agentview_pos), quat=list(layout.agentview_quat), fovy=45.0)


def _resolve_goal(task: TaskSpec) -> tuple[str, str]:
    binary = [p for p in task.goal if len(p.args) == 2]
    if not binary:
        raise ValueError(f"{task.name}: no two-argument goal predicate to take target and goal from")
    return binary[0].args[0], binary[0].args[1]


def placement_plan(task: TaskSpec, infos: dict[str, objects.ObjectInfo]) -> tuple[Placement, ...]:
    """Orders the init predicates so every reference is placed before what rests on it."""
    arena_fixtures = {n for n, c in task.fixtures.items() if c in ARENA_CATEGORIES}
    steps: list[Placement] = []
    owner_of_site = {f"{inst}_{s}": inst for inst, info in infos.items() for s in info.sites}
    placed: set[str] = set()
    pending = list(task.init)
    for _ in range(len(pending) + 1):
        rest = []
        for p in pending:
            step = _resolve(p, task, infos, arena_fixtures, owner_of_site, placed)
            if step is None:
                rest.append(p)
                continue
            steps.append(step)
            if step.kind != "joint":
                placed.add(step.name)
        pending = rest
        if not pending:
            break
    if pending:
        raise ValueError(f"{task.name}: cannot resolve init predicates {pending}")
    missing = [n for n in infos if n not in placed]
    if missing:
        raise ValueError(f"{task.name}: no init predicate places {missing}")
    return tuple(steps)


def _resolve(p: Predicate, task, infos, arena_fixtures, owner_of_site, placed) -> Placement | None:
    if p.name in ("open", "close"):
        (site,) = p.args
        owner = owner_of_site[site]
        joint = site.replace("_region", "_level")
        q = (objects.CABINET_DRAWER_RANGE[0], objects.CABINET_OPEN_BELOW) if p.name == "open" else (0.0, 0.0)
        return Placement("joint", joint, lo=(q[0],), hi=(q[1],), ref=owner)
    if p.name not in ("on", "in"):
        raise ValueError(f"{task.name}: init predicate {p.name!r} is not supported")
    what, where = p.args
    region = task.regions.get(where)
    if region is not None and region.target in arena_fixtures:
        ((x0, y0, x1, y1),) = region.ranges
        yaw = region.yaw_rotation[0] if region.yaw_rotation else (0.0, 0.0)
        return Placement("region", what, lo=(x0, y0), hi=(x1, y1), yaw=yaw, ref=where)
    if where in owner_of_site:
        if owner_of_site[where] not in placed:
            return None
        return Placement("inside" if p.name == "in" else "site", what, ref=where)
    if where in infos:
        if where not in placed:
            return None
        return Placement("stack", what, ref=where)
    raise ValueError(
        f"{task.name}: init predicate {p} refers to {where!r}, which is neither a region nor a placed object"
    )


def build_scene(task: TaskSpec, config: SceneConfig = SceneConfig()) -> Scene:
    """Compiles a BDDL task into a `Scene`. Raises ValueError for unsupported problem classes or
    object categories, naming them."""
    if task.problem_class not in LAYOUTS:
        raise ValueError(
            f"{task.name}: problem class {task.problem_class.value!r} has no scene layout yet; "
            f"supported: {[c.value for c in LAYOUTS]}"
        )
    layout = LAYOUTS[task.problem_class]
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.ls_iterations
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    spec.visual.global_.offwidth = 256
    spec.visual.global_.offheight = 256
    _arena(spec, layout)
    robot.add_panda(spec, layout.robot_base, config.controller)

    infos: dict[str, objects.ObjectInfo] = {}
    fixtures, movable = [], []
    for inst, cat in task.fixtures.items():
        if cat in ARENA_CATEGORIES:
            continue
        body = spec.worldbody.add_body(name=inst, mocap=True, pos=[0, 0, -5])
        infos[inst] = objects.build(cat, body, inst)
        fixtures.append(inst)
    for inst, cat in task.objects.items():
        body = spec.worldbody.add_body(name=inst, pos=[0, 0, -5])
        body.add_freejoint(name=f"{inst}_joint")
        infos[inst] = objects.build(cat, body, inst)
        movable.append(inst)
    for name, region in task.regions.items():
        if region.target in task.fixtures and task.fixtures[region.target] in ARENA_CATEGORIES and region.ranges:
            ((x0, y0, x1, y1),) = region.ranges
            spec.worldbody.add_site(
                name=name,
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[(x1 - x0) / 2, (y1 - y0) / 2, 0.001],
                pos=[(x0 + x1) / 2, (y0 + y1) / 2, layout.surface_z],
                rgba=[0, 0, 0, 0],
            )
    model = spec.compile()
    target, goal = _resolve_goal(task)
    return Scene(
        task=task,
        layout=layout,
        config=config,
        model=model,
        infos=infos,
        movable=tuple(movable),
        fixtures=tuple(fixtures),
        plan=placement_plan(task, infos),
        target=target,
        goal=goal,
    )
