"""The 3D scene: hexapod base, legs and top plate, the textured die, the microscope and its
frustum, the semi-transparent target ghost with its two gizmos (move, turn), and the die's trajectory.

One unit system: metres, in the stage base frame F (z up, origin at the top-plate centre at
home), exactly the core's frames. Poses come from the core's kinematics
(``HexapodGeometry.platform_transform`` / ``platform_joints_world``); nothing is modelled here.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass

import numpy as np
import trimesh
import viser
import viser.transforms as vtf
from numpy.typing import NDArray

from core.geometry import pose_from_platform_transform
from core.hardware.sample import die_mesh
from webapp.lab.snapshot import LabStatics
from webapp.views import CameraFraming, CameraView, box_corners, die_corners, field_corners, frame

Array = NDArray[np.float64]
RGB = tuple[int, int, int]


@dataclass(frozen=True)
class SceneStyle:
    """Sizes (m) and colours of what the scene draws around the core's geometry."""

    base_radius_m: float = 0.055
    base_height_m: float = 0.006
    plate_radius_m: float = 0.035
    plate_thickness_m: float = 0.005
    leg_thickness_m: float = 0.0022
    joint_size_m: float = 0.004
    objective_radius_m: float = 0.011
    objective_length_m: float = 0.045
    body_radius_m: float = 0.017
    body_length_m: float = 0.04
    move_gizmo_px: float = 110.0
    """Length of the target's translation arrows on screen (viser's ``fixed`` gizmo: the same size
    at every zoom)."""
    turn_gizmo_px: float = 300.0
    """Scale of the rotation gizmo: its quarter rings (radius 0.65 of it, ~195 px) lie well beyond
    the arrows' tips, so a drag aimed at an arrow does not catch a ring."""
    ghost_opacity: float = 0.45
    ghost_outline_px: float = 3.0
    ghost_clearance_m: float = 20e-6
    trajectory_thickness_px: float = 3.0
    base_color: RGB = (110, 116, 128)
    leg_color: RGB = (196, 150, 60)
    plate_color: RGB = (72, 78, 92)
    microscope_color: RGB = (180, 186, 196)
    frustum_color: RGB = (230, 90, 40)
    ghost_color: RGB = (0, 210, 255)
    """Cyan: apart from the grey die, the orange frustum and the magenta trajectory."""
    trajectory_color: RGB = (220, 30, 120)
    lean_lighting: bool = True
    """Default lights without shadows or environment map (cheap on software WebGL)."""
    unlit: bool = True
    """Solids drawn unlit, with their shading baked into vertex colours for a fixed light
    (:func:`shaded_colors`) and the die's albedo texture as it is: three.js's cheapest material.
    A browser without a GPU shades every pixel of the base and the plate, which fill the die
    view, on the CPU: SwiftShader took 216 ms of CPU a frame lit, 99 ms unlit
    (``benchmarks/scene_render_bench.py``, docs/performance.md)."""
    light_direction: tuple[float, float, float] = (-0.35, -0.55, 1.0)
    """Where the baked light comes from (F; above the stage, on the viewers' side)."""
    ambient: float = 0.55
    """Share of a solid's colour that faces turned away from the baked light keep."""
    floor_grid: bool = False
    """A 1 cm grid under the hexapod: costs about a third of a frame with software WebGL."""
    camera_fov_rad: float = math.radians(40.0)
    """Vertical field of view of the 3D view (viser's 75° distorts the die seen from a few cm)."""
    view_margin: float = 0.88
    """Fraction of the canvas a framed view fills."""
    default_aspect: float = 0.55
    """Canvas width / height assumed before a browser reports its own (the 3D view sits between
    the docked panels)."""


def shaded_colors(mesh: trimesh.Trimesh, rgb: RGB, light: Array, ambient: float) -> NDArray[np.uint8]:
    """Per-vertex colours of ``mesh`` (its normals in the frame ``light`` is given in) lit by a
    distant light from ``light`` on a Lambertian surface of sRGB colour ``rgb``, plus ``ambient``;
    linear, as glTF's vertex colours are (the browser shows ``rgb`` where the light falls square)."""
    lamb = np.clip(mesh.vertex_normals @ (np.asarray(light, float) / np.linalg.norm(light)), 0.0, 1.0)
    shade = ambient + (1.0 - ambient) * lamb
    srgb = np.asarray(rgb, float) / 255.0
    linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    rgba = np.empty((len(mesh.vertices), 4), np.uint8)
    rgba[:, :3] = np.clip(np.rint(255.0 * shade[:, None] * linear), 0, 255)
    rgba[:, 3] = 255
    return rgba


def unlit_glb(mesh: trimesh.Trimesh, opacity: float = 1.0) -> bytes:
    """``mesh`` as binary glTF whose material is unlit (``KHR_materials_unlit``: three.js draws it
    with ``MeshBasicMaterial``): its texture or vertex colours shown as they are."""
    glb = mesh.export(file_type="glb")
    assert isinstance(glb, bytes)
    (json_len,) = struct.unpack_from("<I", glb, 12)
    doc = json.loads(glb[20 : 20 + json_len])
    materials = doc.setdefault("materials", [])
    if not materials:
        materials.append({"pbrMetallicRoughness": {}})
        for m in doc["meshes"]:
            for prim in m["primitives"]:
                prim["material"] = 0
    for mat in materials:
        mat.setdefault("extensions", {})["KHR_materials_unlit"] = {}
        if opacity < 1.0:
            pbr = mat.setdefault("pbrMetallicRoughness", {})
            pbr["baseColorFactor"] = [*pbr.get("baseColorFactor", [1.0, 1.0, 1.0, 1.0])[:3], float(opacity)]
            mat["alphaMode"] = "BLEND"
    doc["extensionsUsed"] = sorted({*doc.get("extensionsUsed", []), "KHR_materials_unlit"})
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)  # chunks are 4-byte aligned
    body = struct.pack("<I4s", len(text), b"JSON") + text + glb[20 + json_len :]
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def wxyz_from_matrix(R: Array) -> NDArray[np.floating]:
    return vtf.SO3.from_matrix(np.asarray(R, float)).wxyz


def die_transform(statics: LabStatics, q: Array) -> Array:
    """T_FD: the die's top-face frame in F for stage pose q (m, rad)."""
    return statics.geometry.platform_transform(np.asarray(q, float)) @ statics.T_PD


def stage_pose_from_die(statics: LabStatics, T_FD: Array) -> Array:
    """The stage pose q whose die top-face frame is T_FD (inverse of :func:`die_transform`)."""
    T_FP = np.asarray(T_FD, float) @ np.linalg.inv(statics.T_PD)
    return pose_from_platform_transform(T_FP, statics.geometry.pivot)


def matrix_from_pose(position: Array, wxyz: Array) -> Array:
    T = np.eye(4)
    T[:3, :3] = vtf.SO3(np.asarray(wxyz, float)).as_matrix()
    T[:3, 3] = np.asarray(position, float)
    return T


def box_edges(lo: Array, hi: Array) -> NDArray[np.float32]:
    """The 12 edges of an axis-aligned box, as (12, 2, 3) line segments."""
    c = box_corners(lo, hi)  # index 4i + 2j + k for the (lo, hi) choice of x, y, z
    pairs = [(a, a | bit) for bit in (1, 2, 4) for a in range(8) if not a & bit]
    return np.array([[c[a], c[b]] for a, b in pairs], np.float32)


def frustum_scale(fov: float, aspect: float, depth_m: float) -> float:
    """Scale for viser's frustum so it reaches ``depth_m`` (viser normalises its volume)."""
    y = math.tan(fov / 2.0)
    return depth_m * (y * aspect * y / 3.0) ** (1.0 / 3.0)


def add_cylinder(
    scene: viser.SceneApi,
    style: SceneStyle,
    name: str,
    radius_m: float,
    height_m: float,
    color: RGB,
    position: tuple[float, float, float],
    opacity: float | None = None,
    R_F_node: Array | None = None,
) -> None:
    """A cylinder along its node's z; ``R_F_node``: the node's orientation in F (for the baked light)."""
    if not style.unlit:
        scene.add_cylinder(name, radius=radius_m, height=height_m, color=color, opacity=opacity, position=position)
        return
    mesh = trimesh.creation.cylinder(radius=radius_m, height=height_m, sections=32)
    add_unlit(scene, style, name, mesh, color, position, 1.0 if opacity is None else opacity, R_F_node)


def add_unlit(
    scene: viser.SceneApi,
    style: SceneStyle,
    name: str,
    mesh: trimesh.Trimesh,
    color: RGB,
    position: tuple[float, float, float],
    opacity: float = 1.0,
    R_F_node: Array | None = None,
) -> None:
    """``mesh`` unlit, shaded for :attr:`SceneStyle.light_direction` (sharp edges kept sharp)."""
    mesh = trimesh.graph.smooth_shade(mesh, angle=math.radians(30.0))
    light = np.asarray(style.light_direction, float)
    if R_F_node is not None:
        light = np.asarray(R_F_node, float).T @ light
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=shaded_colors(mesh, color, light, style.ambient))
    glb = unlit_glb(mesh, opacity)
    scene.add_glb(name, glb, position=position, cast_shadow=False, receive_shadow=False)


class LabScene:
    """Owns the scene nodes; ``show_*`` methods are called by the presenter thread only."""

    def __init__(self, server: viser.ViserServer, statics: LabStatics, style: SceneStyle = SceneStyle()):
        self.server, self.statics, self.style = server, statics, style
        sc = server.scene
        sc.set_up_direction("+z")
        # Browsers without a GPU render with SwiftShader on the CPU the servo needs: no shadows,
        # no image-based lighting (together they cost a core even when nothing moves).
        sc.configure_default_lights(enabled=True, cast_shadow=False)
        sc.configure_environment_map(None if style.lean_lighting else "warehouse")
        if style.lean_lighting:
            sc.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255), ground_color=(90, 90, 100), intensity=1.6)
        self._stage_pose, self._target_pose = np.zeros(6), np.zeros(6)
        self.cameras = CameraFraming(self.framed, style.camera_fov_rad, style.default_aspect)
        """Frames each browser's camera to a view; the "3D view" toggle."""
        server.initial_camera.fov = style.camera_fov_rad
        server.initial_camera.up = (0.0, 0.0, 1.0)
        server.initial_camera.near = 0.001
        server.initial_camera.far = 5.0
        self.frame_initial_camera()
        g = statics.geometry
        base_z = float(np.min(g.base_joints[:, 2]))
        if style.floor_grid:
            sc.add_grid(
                "/floor",
                0.4,
                0.4,
                plane="xy",
                cell_size=0.01,
                section_size=0.05,
                position=(0.0, 0.0, base_z - style.base_height_m),
                fade_distance=1.0,
            )
        add_cylinder(
            self.server.scene,
            self.style,
            "/stage/base",
            style.base_radius_m,
            style.base_height_m,
            style.base_color,
            position=(0.0, 0.0, base_z - style.base_height_m / 2),
        )
        sc.add_point_cloud(
            "/stage/base_joints",
            points=np.asarray(g.base_joints, np.float32),
            colors=style.leg_color,
            point_size=style.joint_size_m,
            point_shape="circle",
        )
        self.legs = sc.add_line_segments(
            "/stage/legs", points=self._leg_points(np.zeros(6)), colors=style.leg_color, thickness=style.leg_thickness_m
        )
        self.platform = sc.add_frame("/stage/platform", show_axes=False)
        add_cylinder(
            self.server.scene,
            self.style,
            "/stage/platform/plate",
            style.plate_radius_m,
            style.plate_thickness_m,
            style.plate_color,
            position=(0.0, 0.0, -style.plate_thickness_m / 2),
        )
        sc.add_point_cloud(
            "/stage/platform/joints",
            points=np.asarray(g.platform_joints, np.float32),
            colors=style.leg_color,
            point_size=style.joint_size_m,
            point_shape="circle",
        )
        self._add_die(statics)
        self._add_microscope()
        self._add_target(statics)
        self.trajectory = sc.add_line_segments(
            "/trajectory",
            points=np.zeros((1, 2, 3), np.float32),
            colors=style.trajectory_color,
            thickness=style.trajectory_thickness_px,
            thickness_units="screen",
            visible=False,
        )
        self._shown_traj_len = -1

    def _add_die(self, statics: LabStatics) -> None:
        """The die's textured mesh on the platform (a node of the same name replaces it)."""
        name, position, wxyz = "/stage/platform/die", tuple(statics.T_PD[:3, 3]), wxyz_from_matrix(statics.T_PD[:3, :3])
        if self.style.unlit:
            glb = unlit_glb(die_mesh(statics.die))
            self.server.scene.add_glb(name, glb, position=position, wxyz=wxyz, cast_shadow=False, receive_shadow=False)
        else:
            self.server.scene.add_mesh_trimesh(name, die_mesh(statics.die), position=position, wxyz=wxyz)

    def _add_ghost(self, statics: LabStatics) -> None:
        """The die's ghost at the target, outlined."""
        sc, style, spec = self.server.scene, self.style, statics.die.spec
        # A little larger than the die, so its faces never sit in the die's (no z-fighting once
        # the die reaches it), and outlined, so its edges show against the die's texture.
        size = np.array([spec.width_m, spec.height_m, spec.thickness_m]) + 2 * style.ghost_clearance_m
        centre = (0.0, 0.0, -spec.thickness_m / 2)
        if style.unlit:
            box = trimesh.creation.box(extents=size)
            add_unlit(
                self.server.scene, self.style, "/target/turn/ghost", box, style.ghost_color, centre, style.ghost_opacity
            )
        else:
            sc.add_box(
                "/target/turn/ghost",
                color=style.ghost_color,
                dimensions=tuple(size),
                position=centre,
                opacity=style.ghost_opacity,
            )
        sc.add_line_segments(
            "/target/turn/outline",
            points=box_edges(-size / 2 - (0, 0, spec.thickness_m / 2), size / 2 - (0, 0, spec.thickness_m / 2)),
            colors=style.ghost_color,
            thickness=style.ghost_outline_px,
            thickness_units="screen",
        )

    def show_die(self, statics: LabStatics) -> None:
        """A new die (the user's sample): its mesh and the target's ghost redrawn at its size."""
        self.statics = statics
        self._add_die(statics)
        self._add_ghost(statics)

    def _add_target(self, statics: LabStatics) -> None:
        """Two gizmos that drag the desired pose, with the die's ghost at the target.

        ``/target`` only translates (its arrows stay along F's axes); its child ``/target/turn``
        only rotates, about the die's top-face centre, with rings beyond the arrows' tips. The
        target's die frame is the two composed (:meth:`target_pose`).
        """
        sc, style = self.server.scene, self.style
        spec = statics.die.spec
        T = die_transform(statics, np.zeros(6))
        self.gizmo = sc.add_transform_controls(
            "/target",
            scale=style.move_gizmo_px,
            line_width=3.0,
            fixed=True,
            depth_test=False,
            disable_rotations=True,
            position=tuple(T[:3, 3]),
        )
        self.turn_gizmo = sc.add_transform_controls(
            "/target/turn",
            scale=style.turn_gizmo_px,
            disable_axes=True,
            disable_sliders=True,
            line_width=3.0,
            fixed=True,
            depth_test=False,
            wxyz=wxyz_from_matrix(T[:3, :3]),
        )
        self._add_ghost(statics)
        self.target_label = sc.add_label(  # drawn over everything: the ghost may lie inside the stage
            "/target/turn/label", "target", position=(0.0, 0.0, spec.thickness_m), anchor="bottom-left"
        )

    def _add_microscope(self) -> None:
        s, st, sc = self.statics, self.style, self.server.scene
        w, h = s.image_size
        d = s.projection_distance_m
        fov = 2.0 * math.atan(h * s.pixel_m / 2.0 / d)
        aspect = w / h
        cam = sc.add_frame(
            "/microscope", show_axes=False, position=tuple(s.T_Fc[:3, 3]), wxyz=wxyz_from_matrix(s.T_Fc[:3, :3])
        )
        del cam
        # Camera frame: OpenCV convention (z along the optical axis, towards the die).
        sc.add_camera_frustum(
            "/microscope/frustum",
            fov=fov,
            aspect=aspect,
            scale=frustum_scale(fov, aspect, d),
            color=st.frustum_color,
            thickness=1.5,
            thickness_units="screen",
        )
        R_Fc = s.T_Fc[:3, :3]
        objective = (0.0, 0.0, st.objective_length_m / 2)
        add_cylinder(
            self.server.scene,
            self.style,
            "/microscope/objective",
            st.objective_radius_m,
            st.objective_length_m,
            st.microscope_color,
            objective,
            0.45,
            R_Fc,
        )
        body = (0.0, 0.0, -st.body_length_m / 2)
        add_cylinder(
            self.server.scene,
            self.style,
            "/microscope/body",
            st.body_radius_m,
            st.body_length_m,
            st.microscope_color,
            body,
            None,
            R_Fc,
        )

    def _leg_points(self, q: Array) -> NDArray[np.float32]:
        g = self.statics.geometry
        return np.stack([g.base_joints, g.platform_joints_world(q)], axis=1).astype(np.float32)

    # -- updates (presenter thread) -----------------------------------------------------------
    def show_stage(self, q: Array) -> None:
        self._stage_pose = np.asarray(q, float)
        T = self.statics.geometry.platform_transform(np.asarray(q, float))
        self.platform.position = T[:3, 3]
        self.platform.wxyz = wxyz_from_matrix(T[:3, :3])
        self.legs.points = self._leg_points(q)
        self._label_target()

    def note_target(self, q: Array) -> None:
        """The target a gizmo drag set: the gizmos already show it; the label and the die view follow."""
        self._target_pose = np.asarray(q, float)
        self._label_target()

    def show_target(self, q: Array) -> None:
        self._target_pose = np.asarray(q, float)
        T = die_transform(self.statics, q)
        self.gizmo.position = T[:3, 3]
        self.gizmo.wxyz = (1.0, 0.0, 0.0, 0.0)
        self.turn_gizmo.wxyz = wxyz_from_matrix(T[:3, :3])
        self._label_target()

    def _label_target(self) -> None:
        """'target', with how far below or above the die it lies when that hides it (10 µm steps)."""
        dz = die_transform(self.statics, self._target_pose)[2, 3] - die_transform(self.statics, self._stage_pose)[2, 3]
        steps = int(round(dz / 10e-6))
        text = (
            "target"
            if abs(steps) * 10e-6 < self.statics.die.spec.thickness_m
            else (f"target, {abs(steps) * 10} µm {'below' if steps < 0 else 'above'}")
        )
        if self.target_label.text != text:
            self.target_label.text = text

    def target_pose(self) -> Array:
        """The stage pose the two gizmos currently show (m, rad)."""
        moved = matrix_from_pose(self.gizmo.position, self.gizmo.wxyz)
        turned = matrix_from_pose(self.turn_gizmo.position, self.turn_gizmo.wxyz)
        return stage_pose_from_die(self.statics, moved @ turned)

    def framed(self, view: str, aspect: float) -> CameraView:
        """The camera of ``view`` (:data:`~webapp.views.VIEWS`) for a canvas of width/height ``aspect``."""
        s = self.statics
        if view == "Die":
            poses = (self._stage_pose, self._target_pose)
            points = np.concatenate([die_corners(s, die_transform(s, q)) for q in poses])
        elif view == "Field":
            points = field_corners(s)
        else:
            st, g = self.style, s.geometry
            base_z = float(np.min(g.base_joints[:, 2])) - st.base_height_m
            top = float(s.T_Fc[2, 3]) + st.body_length_m
            r = st.base_radius_m
            points = box_corners(np.array([-r, -r, base_z]), np.array([r, r, top]))
        return frame(view, points, self.style.camera_fov_rad, aspect, self.style.view_margin)

    def frame_initial_camera(self) -> None:
        """The camera a browser starts with: the die view of the poses shown now (each browser
        is framed again to its own canvas once it connects)."""
        start = self.framed("Die", self.style.default_aspect)
        self.server.initial_camera.position = start.position
        self.server.initial_camera.look_at = start.look_at

    def frame_again(self) -> None:
        """Frame the initial camera and every browser's again to the poses shown now (a new start)."""
        self.frame_initial_camera()
        self.cameras.show_again(self.server.get_clients().values())

    def show_trajectory(self, points_camera: Array) -> None:
        """The die's path (Fig. 4d): camera-frame positions (N, 3), drawn in F."""
        n = len(points_camera)
        if n == self._shown_traj_len:
            return
        self._shown_traj_len = n
        if n < 2:
            self.trajectory.visible = False
            return
        T = self.statics.T_Fc
        p = np.asarray(points_camera, float) @ T[:3, :3].T + T[:3, 3]
        self.trajectory.points = np.stack([p[:-1], p[1:]], axis=1).astype(np.float32)
        self.trajectory.visible = True
