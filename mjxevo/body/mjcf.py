"""MJCF export: a body (or a body placed into an MJX template) on a terrain.

The robot is described as a list of `NodeSpec` (one MuJoCo body per rigid cluster).  A
plain export has exactly the body's clusters; the MJX template path (mjxevo.sim.templates.template)
passes extra *parked* nodes and geoms so that every body of a batch has the same tree.
Names are derived from node indices only, so two bodies in the same template produce
identical names (MJX refuses to stack models whose names differ).

Actuation per hinge (SPEC 1): a position servo (kp) and a velocity servo (kv) held at 0,
each written as a `general` actuator with explicit gain/bias so that a parked hinge can
carry zero gains without changing the model's structure.  The torque limit bounds their
sum on the joint (`actuatorfrcrange`), not each actuator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mjxevo.body.genotype import Body
from mjxevo.body.layout import BodyLayout, cached_layout, rot_to_quat
from mjxevo.body.terrain import max_height_between, terrain_xml
from mjxevo.config import BodyConfig, PhysicsConfig, TerrainConfig

PARKED_HALF_SIZE = 0.001
PARKED_MASS = 1e-6


@dataclass
class GeomSlot:
    half_size: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    mass: float
    parked: bool = False


@dataclass
class NodeSpec:
    parent: int  # node index, -1 for the root
    pos: np.ndarray
    quat: np.ndarray
    geoms: list[GeomSlot] = field(default_factory=list)
    active: bool = True  # hosts a real cluster (False: parked, zero gains, no contacts)
    touch_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))


def nodes_from_layout(lay: BodyLayout) -> list[NodeSpec]:
    nodes = []
    for c in lay.clusters:
        geoms = [GeomSlot(g.half_size, g.pos, rot_to_quat(g.rot), g.mass) for g in c.geoms]
        touch = lay.touch_pos[c.hinge_index] if c.hinge_index >= 0 else np.zeros(3)
        nodes.append(NodeSpec(c.parent, c.pos, rot_to_quat(c.rot), geoms, True, touch))
    return nodes


def parked_geom(pos=(0.0, 0.0, 0.0)) -> GeomSlot:
    return GeomSlot(np.full(3, PARKED_HALF_SIZE), np.asarray(pos, dtype=float), np.array([1.0, 0, 0, 0]), PARKED_MASS, parked=True)


def spawn_height(lay: BodyLayout, terrain: TerrainConfig, clearance: float) -> float:
    """Core height that puts the bounding box bottom ``clearance`` above the terrain under it."""
    ground = max_height_between(terrain, float(lay.bbox_min[0]), float(lay.bbox_max[0]))
    return ground + clearance - float(lay.bbox_min[2])


def _vec(v) -> str:
    return " ".join(f"{float(x):.12g}" for x in v)


def _option_xml(physics: PhysicsConfig) -> str:
    return (
        f'<option timestep="{physics.timestep}" integrator="{physics.integrator}" solver="{physics.solver}" '
        f'iterations="{physics.iterations}" ls_iterations="{physics.ls_iterations}" '
        f'tolerance="{physics.tolerance}" cone="{physics.cone}" impratio="{physics.impratio}" '
        f'noslip_iterations="{physics.noslip_iterations}"/>'
        + (f'<default><geom solref="{physics.contact_timeconst} 1"/></default>' if physics.contact_timeconst > 0 else "")
    )


def build_xml(
    nodes: list[NodeSpec],
    spawn_z: float,
    body_cfg: BodyConfig,
    terrain: TerrainConfig,
    physics: PhysicsConfig,
    parked_ridges: TerrainConfig | None = None,
) -> str:
    """MJCF of the nodes on the terrain; ``parked_ridges``: see `terrain_xml`."""
    g = body_cfg.geometry
    # Self-collision: robot geoms collide with each other except within one MuJoCo body (a
    # rigid cluster) and between a body and its parent body (MuJoCo's default parent filter:
    # a hinge's moving link never touches the cluster its frame is fixed to).  Off: robot
    # geoms collide with the terrain only (terrain geoms have contype 0, conaffinity 1).
    robot_contact = 'contype="1" conaffinity="1"' if body_cfg.self_collision else 'contype="1" conaffinity="0"'
    children: dict[int, list[int]] = {i: [] for i in range(-1, len(nodes))}
    for i, n in enumerate(nodes):
        children[n.parent].append(i)

    def body_xml(i: int, indent: str) -> list[str]:
        n = nodes[i]
        pos = np.array([0.0, 0.0, spawn_z]) + n.pos if i == 0 else n.pos
        lines = [f'{indent}<body name="b{i}" pos="{_vec(pos)}" quat="{_vec(n.quat)}">']
        if i == 0:
            lines.append(f'{indent}  <freejoint name="root"/>')
        else:
            # The torque limit bounds the joint's total actuator torque (position servo plus
            # velocity servo), as a servo's motor does: MuJoCo clamps qfrc_actuator per joint.
            lines.append(
                f'{indent}  <joint name="j{i}" type="hinge" axis="0 1 0" limited="true" '
                f'range="{-g.joint_range} {g.joint_range}" armature="{g.armature}" '
                f'actuatorfrclimited="true" actuatorfrcrange="{-g.torque_limit} {g.torque_limit}"/>'
            )
            lines.append(
                f'{indent}  <site name="s{i}" type="box" size="{_vec([g.touch_half_size] * 3)}" '
                f'pos="{_vec(n.touch_pos)}" rgba="1 0 0 0.1"/>'
            )
        for k, geom in enumerate(n.geoms):
            rgba = "0 0 0 0" if geom.parked else ("0.9 0.9 0.2 1" if i == 0 else "0.3 0.5 0.9 1")
            lines.append(
                f'{indent}  <geom name="g{i}_{k}" type="box" size="{_vec(geom.half_size)}" pos="{_vec(geom.pos)}" '
                f'quat="{_vec(geom.quat)}" mass="{geom.mass:.12g}" {robot_contact} rgba="{rgba}"/>'
            )
        for c in children[i]:
            lines.extend(body_xml(c, indent + "  "))
        lines.append(f"{indent}</body>")
        return lines

    asset, ground = terrain_xml(terrain, parked_ridges)
    actuators, sensors = [], []
    for i in range(1, len(nodes)):
        kp = g.kp if nodes[i].active else 0.0
        kv = g.kv if nodes[i].active else 0.0
        actuators.append(
            f'<general name="p{i}" joint="j{i}" gaintype="fixed" biastype="affine" gainprm="{kp}" '
            f'biasprm="0 {-kp} 0" ctrllimited="true" ctrlrange="{-g.joint_range} {g.joint_range}"/>'
        )
        actuators.append(
            f'<general name="v{i}" joint="j{i}" gaintype="fixed" biastype="affine" gainprm="{kv}" '
            f'biasprm="0 0 {-kv}" ctrllimited="true" ctrlrange="-1 1"/>'
        )
        sensors.append(f'<touch name="t{i}" site="s{i}"/>')
    robot = "\n".join(body_xml(0, "    "))
    numerics = [("max_contact_points", physics.max_contacts), ("max_geom_pairs", physics.max_geom_pairs)]
    numerics = "".join(f'<numeric name="{k}" data="{v}"/>' for k, v in numerics if v > 0)
    custom = f"<custom>{numerics}</custom>" if numerics else ""
    return f"""<mujoco model="mjxevo">
  <compiler angle="radian" autolimits="true"/>
  {_option_xml(physics)}
  <size memory="64M"/>
  {custom}
  <asset>{asset}</asset>
  <worldbody>
    <light pos="0 0 5" dir="0 0 -1" directional="true"/>
    {ground}
{robot}
  </worldbody>
  <actuator>
    {chr(10).join('    ' + a for a in actuators).strip()}
  </actuator>
  <sensor>
    {chr(10).join('    ' + s for s in sensors).strip()}
  </sensor>
</mujoco>
"""


def body_to_mjcf(
    body: Body,
    body_cfg: BodyConfig,
    terrain: TerrainConfig,
    physics: PhysicsConfig,
    clearance: float = 0.1,
) -> str:
    """MJCF of one body on one terrain, unpadded (what the MuJoCo C backend and viewers load)."""
    lay = cached_layout(body, body_cfg.geometry)  # the layout kept from the body's validation
    return build_xml(nodes_from_layout(lay), spawn_height(lay, terrain, clearance), body_cfg, terrain, physics)
