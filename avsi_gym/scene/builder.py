"""Assemble the AVSI scene's MJCF from a :class:`SceneSpec`.

Contact filtering is part of the design, because flex-vs-rigid contacts are
where the time goes:

=========  ========  ===========  ==========================================
bit         contype   conaffinity  who
=========  ========  ===========  ==========================================
rigid (1)   1         1            floor, mount cup
shunt       2         1            the shunt: touches rigid things and the flex
flex        2         2            the vessel: touches only the shunt
=========  ========  ===========  ==========================================

A pair collides when ``contype_a & conaffinity_b`` or ``contype_b & conaffinity_a``.
The vessel therefore never collides with itself, the holders, the mount or the
arms: the arms act on it only through the grasp constraint. The arms' geoms are
visual only.
"""

from __future__ import annotations

import math

import numpy as np

from avsi_gym.scene.spec import MAX_RENDER_HEIGHT, MAX_RENDER_WIDTH, ArmSpec, SceneSpec
from avsi_gym.scene.vessel import RimIrregularity, VesselMesh, build_vessel_mesh

JAW_CENTRE_TO_TIPS = 3.0e-3
"""The tip frame sits at the jaw's grasp centre, this far above the finger tips."""
FINGER_LENGTH = 8.0e-3
JAW_TOP = 9.0e-3
"""The top of the wrist block above the tip frame, m (the jaw and wrist span -3 to +9 mm)."""
CONTACT_SOLREF = "-2e7 -1e4"
"""Direct (stiffness, damping) per unit mass for the vessel wall's contacts, the grasp and the
shunt weld: the wall's vertices weigh milligrams, and a softer law let the shunt sink 1.6 mm
into the 1.5 mm wall."""


RIGID_CONTACT_SOLREF = "-1e5 -632"
"""Direct (stiffness, damping) per unit mass of contacts between rigid geoms: the shunt on
the mount cup and the table. A critically damped spring with a 20 ms period, five physics
steps, which the 4 ms step follows.

The wall's law (:data:`CONTACT_SOLREF`) is a spring with a 1.4 ms period. On the shunt's
rigid contacts it never let a released shunt come to rest in the cup: it hopped 2-23 mm off
the floor, and now and then a kick drove it through the vessel wall or threw it out of the
scene (all 12 S of a 100-trial scripted run at 30 deg / 8 mm). A shunt thrown at the cup
wall at 0.8 m/s still stops within 1.2 mm (a time-constant law at two steps let it 10 mm
in; a stiffer 1e6 ended 1 of those 100 trials in S). Contacts of the shunt with the wall
keep the wall's law: MuJoCo takes the element-wise minimum when either side's ``solref`` is
direct.
"""
GRASP_RINGS = 2
"""A grasp can clamp the rim ring and the ring below it."""


def rotation_about_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def vessel_frame(spec: SceneSpec) -> tuple[np.ndarray, np.ndarray]:
    """(R_world_vessel, p_world_vessel)."""
    return rotation_about_x(spec.vessel_angle), np.asarray(spec.vessel.rim_centre, dtype=float)


def _fmt(values) -> str:
    return " ".join(f"{v:.9g}" for v in np.ravel(values))


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def camera_pose(spec: SceneSpec) -> tuple[np.ndarray, np.ndarray]:
    """(p_world_cam, R_world_cam) of the paper's camera; MuJoCo cameras look along -z."""
    cam = spec.camera
    target = np.asarray(spec.vessel.rim_centre)
    back = np.array([0.0, -math.cos(cam.elevation), math.sin(cam.elevation)])
    x_axis = np.array([1.0, 0.0, 0.0])
    y_axis = np.cross(back, x_axis)
    return target + cam.distance * back, np.stack([x_axis, y_axis, back], axis=1)


def shunt_centre(spec: SceneSpec, p_world_psm2: np.ndarray) -> np.ndarray:
    """Where the middle of the shunt's axis is, world frame, m, with PSM2's tip at ``p_world_psm2``
    in its start orientation (jaw pointing down)."""
    sh = spec.shunt
    return np.asarray(p_world_psm2, dtype=float) + np.array([0.0, 0.0, sh.grip_offset - 0.5 * sh.length])


def jaw_centre(p_world_psm1: np.ndarray) -> np.ndarray:
    """The middle of PSM1's open jaw and wrist (finger tips to wrist top), world frame, m, with
    its tip at ``p_world_psm1`` in its start orientation."""
    return np.asarray(p_world_psm1, dtype=float) + np.array([0.0, 0.0, 0.5 * (JAW_TOP - JAW_CENTRE_TO_TIPS)])


def shunt_start_centre(spec: SceneSpec) -> np.ndarray:
    """:func:`shunt_centre` with PSM2 at its start position."""
    return shunt_centre(spec, spec.psm2.start_position)


def jaw_start_centre(spec: SceneSpec) -> np.ndarray:
    """:func:`jaw_centre` with PSM1 at its start position."""
    return jaw_centre(spec.psm1.start_position)


WORKSPACE_CAMERA = "workspace_cam"
"""The paper's camera cut to the workspace (:func:`workspace_camera`): what ``avsi-dvrk sim-server``
serves as its camera, the frame a dVRK run perceives the rim and tracks the tools in."""
WORKSPACE_HALF_SIZE = (68.0e-3, 44.0e-3)
"""Half the workspace frame's width and height at the rim's distance, m: PSM2's shunt and PSM1's
jaw lie 40 and 35 mm to either side of the rim and 30 mm above it at their starts, and their 40 mm
crops (turned toward them, so their corners reach further) must fit in with a few mm to spare."""


def workspace_camera(spec: SceneSpec) -> tuple[float, int, int]:
    """(fovy deg, width px, height px) of :data:`WORKSPACE_CAMERA`: the paper's camera, its axis
    through the rim's centre, cut to 136 x 88 mm there at the paper's pixel density
    (``CameraSpec.roi_px`` per ``roi_size``: 6.4 px/mm, the 1920x1200 sensor's at 0.5 m). A
    centred cut of the sensor, so every pixel is one the real camera has."""
    cam = spec.camera
    px_per_m = cam.roi_px / cam.roi_size
    width, height = (int(round(2.0 * half * px_per_m)) for half in WORKSPACE_HALF_SIZE)
    fovy = math.degrees(2.0 * math.atan(0.5 * height / px_per_m / cam.distance))
    return fovy, width, height


def _optical_centre(spec: SceneSpec, p_world_cam: np.ndarray | None) -> np.ndarray:
    """``p_world_cam``, or the paper camera's optical centre when None (world, m)."""
    return camera_pose(spec)[0] if p_world_cam is None else np.asarray(p_world_cam, dtype=float)


def crop_camera_pose(spec: SceneSpec, target: np.ndarray, p_world_cam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(p_world_cam, R_world_cam) of a crop of the paper's camera turned toward ``target``
    (world, m): ``tool_cam`` (the shunt at PSM2's start) and ``jaw_cam`` (PSM1's jaw at its
    start). A crop of the same sensor; MuJoCo cameras look along -z. ``p_world_cam``: the
    camera's optical centre (default: the paper camera's; a dVRK's calibration gives its own)."""
    cam_pos = _optical_centre(spec, p_world_cam)
    back = cam_pos - np.asarray(target, dtype=float)
    back /= np.linalg.norm(back)
    x_axis = np.cross([0.0, 0.0, 1.0], back)  # horizontal, like the paper camera's x
    x_axis /= np.linalg.norm(x_axis)
    return cam_pos, np.stack([x_axis, np.cross(back, x_axis), back], axis=1)


def crop_camera_fovy_deg(spec: SceneSpec, target: np.ndarray, p_world_cam: np.ndarray | None = None) -> float:
    """Field of view of a crop camera: a square of ``CameraSpec.roi_size`` at ``target``'s distance."""
    distance = np.linalg.norm(_optical_centre(spec, p_world_cam) - np.asarray(target, dtype=float))
    return math.degrees(2.0 * math.atan(0.5 * spec.camera.roi_size / distance))


def _crop_camera_xml(name: str, spec: SceneSpec, target: np.ndarray) -> str:
    cam_pos, R = crop_camera_pose(spec, target)
    fovy = crop_camera_fovy_deg(spec, target)
    return f'<camera name="{name}" pos="{_fmt(cam_pos)}" xyaxes="{_fmt(R[:, 0])} {_fmt(R[:, 1])}" fovy="{fovy:.6g}"/>'


def _arm_xml(arm: ArmSpec) -> str:
    name = arm.name
    rgba = "0.75 0.75 0.78 1"
    contact = 'contype="0" conaffinity="0"'
    fingers = []
    for side, sign in (("a", 1.0), ("b", -1.0)):
        pivot_z = FINGER_LENGTH - JAW_CENTRE_TO_TIPS
        fingers.append(
            f"""
        <body name="{name}_finger_{side}" pos="0 0 {pivot_z:.6g}" gravcomp="1">
          <joint name="{name}_jaw_{side}" type="hinge" axis="0 {sign:g} 0" armature="1e-5" damping="1e-4"/>
          <inertial pos="0 0 {-FINGER_LENGTH / 2:.6g}" mass="0.002" diaginertia="2e-8 2e-8 2e-9"/>
          <geom type="box" size="0.0004 0.001 {FINGER_LENGTH / 2:.6g}" pos="{sign * 0.0006:.6g} 0 {-FINGER_LENGTH / 2:.6g}"
                rgba="{rgba}" {contact} friction="0.8" group="1"/>
        </body>"""
        )
    return f"""
    <body name="{name}_base" pos="{_fmt(arm.start_position)}">
      <body name="{name}_tool" gravcomp="1">
        <joint name="{name}_x" type="slide" axis="1 0 0" armature="0.05" damping="2"/>
        <joint name="{name}_y" type="slide" axis="0 1 0" armature="0.05" damping="2"/>
        <joint name="{name}_z" type="slide" axis="0 0 1" armature="0.05" damping="2"/>
        <joint name="{name}_yaw" type="hinge" axis="0 0 1" armature="2e-4" damping="0.01"/>
        <joint name="{name}_pitch" type="hinge" axis="0 1 0" armature="2e-4" damping="0.01"/>
        <joint name="{name}_roll" type="hinge" axis="1 0 0" armature="2e-4" damping="0.01"/>
        <inertial pos="0 0 0.02" mass="0.05" diaginertia="1e-5 1e-5 1e-6"/>
        <site name="{name}_tip" size="0.0008" rgba="1 0 0 1" group="4"/>
        <geom type="capsule" fromto="0 0 0.009 0 0 0.09" size="0.0028" rgba="0.25 0.25 0.28 1"
              contype="0" conaffinity="0" group="1"/>
        <geom name="{name}_wrist" type="box" size="0.0015 0.0015 0.002" pos="0 0 {JAW_TOP - 0.002:.6g}" rgba="{rgba}" {contact} group="1"/>
        {"".join(fingers)}
      </body>
    </body>"""


def _arm_actuators(arm: ArmSpec) -> str:
    n = arm.name
    kp_t, kp_r, f_t = arm.translation_kp, arm.rotation_kp, arm.translation_force_limit
    lines = [
        f'<position name="{n}_{axis}" joint="{n}_{axis}" kp="{kp_t:g}" dampratio="1" forcerange="{-f_t:g} {f_t:g}"/>'
        for axis in ("x", "y", "z")
    ]
    lines += [
        f'<position name="{n}_{axis}" joint="{n}_{axis}" kp="{kp_r:g}" dampratio="1" forcerange="-1 1"/>'
        for axis in ("yaw", "pitch", "roll")
    ]
    # Each finger turns by half the jaw angle.
    lines += [
        f'<position name="{n}_jaw_{s}" joint="{n}_jaw_{s}" kp="0.05" dampratio="1"/>' for s in ("a", "b")
    ]
    return "\n    ".join(lines)


def _shunt_xml(spec: SceneSpec) -> str:
    sh = spec.shunt
    ro = 0.5 * sh.outer_diameter
    centre_z = sh.grip_offset - 0.5 * sh.length
    # Principal inertia of a thick-walled tube.
    ri = ro - sh.wall_thickness
    m = sh.mass
    i_axial = 0.5 * m * (ro**2 + ri**2)
    i_trans = m * (3 * (ro**2 + ri**2) + sh.length**2) / 12.0
    p = spec.psm2.start_position
    return f"""
    <body name="shunt" pos="{_fmt(p)}">
      <freejoint name="shunt_free"/>
      <inertial pos="0 0 {centre_z:.9g}" mass="{m:.9g}" diaginertia="{i_trans:.6g} {i_trans:.6g} {i_axial:.6g}"/>
      <geom name="shunt_wall" type="cylinder" size="{ro:.9g} {0.5 * sh.length:.9g}" pos="0 0 {centre_z:.9g}"
            contype="2" conaffinity="1" condim="3" friction="{sh.friction:g} 0.005 0.0001"
            rgba="0.85 0.92 0.95 0.55" group="0"/>
      <site name="shunt_leading_end" pos="0 0 {sh.grip_offset - sh.length:.9g}" size="0.0005" group="4"/>
      <site name="shunt_trailing_end" pos="0 0 {sh.grip_offset:.9g}" size="0.0005" group="4"/>
    </body>"""


def _vessel_bodies_xml(spec: SceneSpec, mesh: VesselMesh) -> tuple[str, str, list[str]]:
    """Vertex bodies, the mount with its cup and holders, and each vertex's body name."""
    v = spec.vessel
    R, p = vessel_frame(spec)
    world_vertices = mesh.vertices @ R.T + p

    body_of = [f"vv{i}" for i in range(len(mesh.vertices))]
    local = np.array(mesh.vertices)  # pinned vertices are given in their holder's frame
    for i in mesh.mount_vertices():
        body_of[i] = "vessel_mount"
    holder_xml = []
    holder_pos = []
    for h, group in enumerate(mesh.holder_vertex_groups()):
        rim_vertex = mesh.vertices[group[0]]
        holder_pos.append(rim_vertex)
        for i in group:
            body_of[i] = f"holder{h}"
            local[i] = mesh.vertices[i] - rim_vertex
        radial = rim_vertex[:2] / np.linalg.norm(rim_vertex[:2])
        yaw = math.atan2(radial[1], radial[0])
        holder_xml.append(
            f"""
      <body name="holder{h}" pos="{_fmt(rim_vertex)}" euler="0 0 0">
        <geom type="box" size="0.0035 0.0012 0.0035" pos="{_fmt(np.r_[radial * 0.0016, -0.0015])}"
              euler="0 0 {yaw:.6g}" rgba="0.35 0.35 0.38 1" contype="0" conaffinity="0" group="1"/>
        <geom type="box" size="0.0035 0.0012 0.0035" pos="{_fmt(np.r_[-radial * 0.0016, -0.0015])}"
              euler="0 0 {yaw:.6g}" rgba="0.35 0.35 0.38 1" contype="0" conaffinity="0" group="1"/>
        <geom type="capsule" fromto="{_fmt(np.r_[radial * 0.002, 0.002])} {_fmt(np.r_[radial * 0.06, 0.05])}"
              size="0.0025" rgba="0.3 0.3 0.33 1" contype="0" conaffinity="0" group="1"/>
      </body>"""
        )
    for i in mesh.mount_vertices():
        local[i] = mesh.vertices[i]

    # Free vertices: bodies with three world-aligned slides, the fast path of
    # MuJoCo's Newton solver for flex elasticity. Gravity compensation keeps the
    # statics those of the real (much lighter) wall despite the mass scaling.
    area = 2 * math.pi * v.mid_radius * v.free_length
    n_free = sum(1 for b in body_of if b.startswith("vv"))
    vertex_mass = v.density * area * v.wall_thickness * v.mass_scale / n_free
    inertia = vertex_mass * 1e-8
    free_xml = []
    for i, name in enumerate(body_of):
        if not name.startswith("vv"):
            continue
        local[i] = 0.0
        free_xml.append(
            f'<body name="{name}" pos="{_fmt(world_vertices[i])}" gravcomp="1">'
            f'<inertial pos="0 0 0" mass="{vertex_mass:.6g}" diaginertia="{inertia:.3g} {inertia:.3g} {inertia:.3g}"/>'
            f'<joint type="slide" axis="1 0 0"/><joint type="slide" axis="0 1 0"/>'
            f'<joint type="slide" axis="0 0 1"/></body>'
        )

    cup = _mount_cup_xml(spec)
    quat = _quat_from_matrix(R)
    mount = f"""
    <body name="vessel_mount" pos="{_fmt(p)}" quat="{_fmt(quat)}">
      {cup}
      {"".join(holder_xml)}
    </body>"""
    flex = f"""
  <deformable>
    <flex name="vessel" dim="2" radius="{0.5 * v.wall_thickness:.6g}" material="latex"
          body="{" ".join(body_of)}"
          vertex="{_fmt(local)}"
          element="{_fmt(mesh.triangles)}">
      <contact contype="2" conaffinity="2" condim="3" friction="{v.friction:g} 0.005 0.0001"
               selfcollide="none" solref="{CONTACT_SOLREF}" solimp="0.95 0.99 0.0002"/>
      <elasticity young="{v.young:g}" poisson="{v.poisson:g}" thickness="{v.elastic_thickness:g}"
                  damping="{v.damping:g}" elastic2d="{"both" if v.bending else "stretch"}"/>
    </flex>
  </deformable>"""
    if v.bead:
        # The rim's bead (VesselSpec.bead): a closed rod through the rim vertices, elastic only
        # (the shell's contact element already touches the shunt), hidden (group 3) so nothing
        # rendered changes. Holder-clamped rim vertices keep their holder-frame offsets.
        rim = mesh.ring_indices(mesh.rim_ring)
        n = len(rim)
        edges = [(j, (j + 1) % n) for j in range(n)]
        bead = f"""
    <flex name="rim_bead" dim="1" radius="{0.5 * v.bead_diameter:.6g}" material="latex"
          body="{" ".join(body_of[i] for i in rim)}"
          vertex="{_fmt(local[rim])}"
          element="{_fmt(edges)}" group="3">
      <contact contype="0" conaffinity="0" selfcollide="none"/>
      <elasticity young="{v.young:g}" poisson="{v.poisson:g}" damping="{v.damping:g}"/>
    </flex>"""
        flex = flex.replace("  </deformable>", bead + "\n  </deformable>")
    return "\n    ".join(free_xml) + mount, flex, body_of


CUP_CONTACT_MARGIN = 0.5e-3
"""Contact margin of the mount cup's walls and floor, m. A released shunt that
tumbles against the box staves otherwise penetrates them 1-3 mm within one 4 ms
step, and the stiff contact then fires it out of the vessel at metres per second
(seen at 30 deg / 8 mm, where it turned 7 of 16 successes into S). With the
margin the contact engages before the overlap; in effect the cup's inner wall is
0.5 mm further in."""


def _mount_cup_xml(spec: SceneSpec) -> str:
    """The rigid lower vessel: a polygonal cup the shunt can rest in."""
    v = spec.vessel
    n = 16
    r_in = 0.5 * v.inner_diameter
    # Thick walls: a released shunt falls at up to ~0.5 m/s, 2 mm per 4 ms step,
    # and must not tunnel through.
    half_t = 0.003
    depth = v.lumen_depth - v.free_length
    z_mid = -v.free_length - 0.5 * depth
    half_w = (r_in + half_t) * math.tan(math.pi / n) + 0.0002
    boxes = []
    for k in range(n):
        a = 2 * math.pi * k / n
        c = np.array([(r_in + half_t) * math.cos(a), (r_in + half_t) * math.sin(a), z_mid])
        boxes.append(
            f'<geom type="box" size="{half_t:g} {half_w:.6g} {0.5 * depth:.6g}" pos="{_fmt(c)}" '
            f'euler="0 0 {a:.6g}" rgba="0.9 0.78 0.35 1" contype="1" conaffinity="1" group="2" '
            f'margin="{CUP_CONTACT_MARGIN:g}"/>'
        )
    boxes.append(
        f'<geom type="cylinder" size="{r_in + 2 * half_t:.6g} {half_t:g}" pos="0 0 {-v.lumen_depth - half_t:.6g}" '
        f'rgba="0.9 0.78 0.35 1" contype="1" conaffinity="1" group="2" margin="{CUP_CONTACT_MARGIN:g}"/>'
    )
    boxes.append(
        f'<geom type="cylinder" size="0.02 0.004" pos="0 0 {-v.lumen_depth - 2 * half_t - 0.004:.6g}" '
        f'rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0" group="1"/>'
    )
    return "\n      ".join(boxes)


def build_mjcf(spec: SceneSpec, irregularity: RimIrregularity | None = None) -> tuple[str, VesselMesh]:
    """The scene's MJCF text and the vessel mesh it was built from."""
    mesh = build_vessel_mesh(spec.vessel, irregularity)
    vessel_bodies, flex, body_of = _vessel_bodies_xml(spec, mesh)
    cam_pos, cam_R = camera_pose(spec)
    cam = spec.camera
    grasp_eqs = []
    for k in range(mesh.rim_ring, mesh.rim_ring - GRASP_RINGS, -1):
        for j in range(spec.vessel.n_around):
            body = body_of[mesh.index(k, j)]
            if body.startswith("vv"):
                grasp_eqs.append(
                    f'<connect name="grasp_{body}" body1="psm1_tool" body2="{body}" anchor="0 0 0" '
                    f'active="false" solref="{CONTACT_SOLREF}"/>'
                )
    xml = f"""<mujoco model="avsi">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{spec.timestep:g}" integrator="discrete" solver="{spec.solver}" iterations="30"
          ls_iterations="12" cone="{spec.cone}">
    <!-- Speculative contacts: a released shunt falls and bounces at up to ~0.8 m/s, 3 mm per
         4 ms step, and without them sank up to 6 mm into the mount cup's walls or the vessel
         wall within one step, then was fired out of the vessel by the stiff contact (most
         of the S failures at 30 deg / 8 mm). Nothing else in the scene moves fast enough to
         be affected. -->
    <flag speculative="enable"/>
  </option>
  <default>
    <!-- Rigid contacts are a spring the physics step follows (RIGID_CONTACT_SOLREF); the flex's own
         contact element keeps the wall's direct law, which wins where the two meet. -->
    <geom solref="{RIGID_CONTACT_SOLREF}"/>
  </default>
  <statistic extent="0.2" center="{_fmt(spec.vessel.rim_centre)}"/>
  <visual>
    <global offwidth="{MAX_RENDER_WIDTH}" offheight="{MAX_RENDER_HEIGHT}"/>
    <map znear="0.05" zfar="10"/>
    <quality shadowsize="2048"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.42 0.45 0.48" rgb2="0.38 0.41 0.44" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 8" reflectance="0.05"/>
    <material name="latex" rgba="0.93 0.80 0.30 1" specular="0.3" shininess="0.4"/>
  </asset>
  <worldbody>
    <light name="key" pos="0 -0.3 0.6" dir="0 0.45 -1" diffuse="0.8 0.8 0.8" castshadow="true"/>
    <light name="fill" pos="0.3 0.2 0.5" dir="-0.5 -0.3 -1" diffuse="0.35 0.35 0.35" castshadow="false"/>
    <geom name="table" type="plane" size="0.3 0.3 0.01" material="table" contype="1" conaffinity="1"/>
    <camera name="paper_cam" pos="{_fmt(cam_pos)}" xyaxes="{_fmt(cam_R[:, 0])} {_fmt(cam_R[:, 1])}" fovy="{cam.fovy:g}"/>
    <camera name="rim_cam" pos="{_fmt(cam_pos)}" xyaxes="{_fmt(cam_R[:, 0])} {_fmt(cam_R[:, 1])}" fovy="{cam.roi_fovy_deg:.6g}"/>
    <camera name="{WORKSPACE_CAMERA}" pos="{_fmt(cam_pos)}" xyaxes="{_fmt(cam_R[:, 0])} {_fmt(cam_R[:, 1])}" fovy="{workspace_camera(spec)[0]:.6g}"/>
    {_crop_camera_xml("tool_cam", spec, shunt_start_centre(spec))}
    {_crop_camera_xml("jaw_cam", spec, jaw_start_centre(spec))}
    {vessel_bodies}
    {_arm_xml(spec.psm1)}
    {_arm_xml(spec.psm2)}
    {_shunt_xml(spec)}
  </worldbody>
  {flex}
  <equality>
    <weld name="psm2_holds_shunt" body1="psm2_tool" body2="shunt" solref="{CONTACT_SOLREF}"/>
    {chr(10).join("    " + e for e in grasp_eqs)}
  </equality>
  <contact>
    <exclude body1="psm2_tool" body2="shunt"/>
  </contact>
  <actuator>
    {_arm_actuators(spec.psm1)}
    {_arm_actuators(spec.psm2)}
  </actuator>
</mujoco>
"""
    return xml, mesh

