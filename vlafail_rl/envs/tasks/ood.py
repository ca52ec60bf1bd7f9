"""Out-of-distribution hooks shared by the vlafail task files.

Each vlafail task subclasses a ManiSkill3 task and mixes in :class:`OODMixin`, which adds the
physical perturbation families as constructor options (all off by default, so the default
construction *is* the in-distribution task, bit for bit; a task may only set its own
``image_camera``, the view image policies are trained and tested with, which nothing in
state observations or physics reads):

- **layout** (``layout_scale > 1``): the manipulated objects spawn *outside* the training
  region: their spawn point is resampled in the ring between the task's spawn rectangle and
  that rectangle scaled by ``layout_scale``, and the objects the task places relative to it
  (goal regions, a second cube) move with it;
- **object properties**: ``object_scale`` (size, where the task supports it), ``mass_scale``
  (mass and inertia together, i.e. density) and ``friction`` (static and dynamic friction of
  the objects' collision shapes);
- **scene**: ``num_distractors`` small free cubes placed around the manipulated object at
  every reset (they are physical, and absent from state observations);
- **robot state** (``robot_init_noise > 0``): Gaussian noise of that standard deviation
  (radians) added to the robot's seven arm joints after the task's own initial-qpos
  randomisation (ManiSkill's ``robot_init_qpos_noise``, std 0.02), clipped to the joint limits
  (the gripper stays open); the state observation (qpos, TCP pose) and images both see it;
- **visual** (seen only by image observations): ``object_color`` (RGBA of the manipulated
  objects) and the lighting: ``light_scale`` (scene lighting intensity), ``light_direction``
  (the direction the key light, the one casting shadows, shines in; ManiSkill's is
  ``(1, 1, -1)``) and ``light_color`` (RGB factors on every light, ambient included);
- **camera** (images only): ``camera_orbit_deg`` (yaw, pitch) orbits the task camera
  (``base_camera``) about its look-at point and ``camera_shift`` (dx, dy, dz) then translates
  it; both rewrite the task's default camera pose deterministically (see
  :func:`moved_camera_pose`). ManiSkill builds one camera pose for all parallel envs, so every
  env of a batch sees the same moved camera; a per-env pose would need the camera mounted on
  a kinematic actor moved in ``_initialize_episode``, which is not built;
- **background** (images only): ``table_color`` and ``floor_color``, RGBA painted over the
  textured render materials of the table (legs included) and of the floor.

None of the visual, camera or background options touches physics or the state observation.

Randomisation only touches the envs being reset (``env_idx``) and draws from ManiSkill's
seeded torch RNG, so a seeded reset is deterministic. On the CPU simulator every reset
rebuilds the scene (see :func:`vlafail_rl.envs.reset_with_fresh_contacts`), so the load hooks
run once per episode: they must set values from the task's configuration, never scale what
the previous load left (``x = config_x * scale``, not ``x *= scale``). The mixin wraps the task's
``_load_scene`` and ``_initialize_episode``; a task supplies small hooks:
:meth:`_ood_primary` (the actor whose spawn defines the layout), :meth:`_ood_movers` (every
actor moved with it), :meth:`_ood_bodies` (actors whose mass, friction and colour change),
optionally :meth:`_ood_before_load`, :meth:`_ood_anchor_xy` and :meth:`_ood_background`, plus the
class attributes ``ood_spawn`` (centre and half extents of the training spawn rectangle) and
``ood_camera`` (the uid of the camera the camera options move).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.sensors.camera import parse_camera_configs
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.structs.pose import Pose

__all__ = ["OODMixin", "moved_camera_pose"]

DISTRACTOR_HALF_SIZE = 0.015
DISTRACTOR_COLORS = ([0.1, 0.3, 0.9, 1.0], [0.9, 0.8, 0.1, 1.0], [0.6, 0.2, 0.7, 1.0])
MIN_PIVOT_DISTANCE = 0.05  # metres in front of the camera, for cameras aimed away from the origin


def _rotation(axis: np.ndarray, angle: float) -> sapien.Pose:
    """The rotation by ``angle`` (radians) about the unit ``axis`` through the origin."""
    return sapien.Pose(q=[np.cos(angle / 2), *(np.sin(angle / 2) * axis)])


def moved_camera_pose(
    pose: sapien.Pose | Pose,
    shift: Sequence[float] = (0.0, 0.0, 0.0),
    orbit_deg: Sequence[float] = (0.0, 0.0),
) -> sapien.Pose:
    """A camera pose orbited about its look-at point, then translated.

    The look-at point (the pivot) is the point of the camera's optical axis (its local +x, as
    in SAPIEN) nearest the world origin, the centre of the tabletop that the tasks aim their
    cameras at; it lies at least ``MIN_PIVOT_DISTANCE`` in front of the camera. The orbit is
    a rigid rotation about that pivot: first ``pitch`` about the camera's horizontal left
    axis (positive raises the camera and makes it look down more steeply), then ``yaw`` about
    the world's vertical axis (positive turns it counter-clockwise seen from above). The pivot
    stays on the optical axis and a camera without roll keeps none. ``shift`` then moves the
    camera by ``(dx, dy, dz)`` metres in the world frame, its orientation unchanged.

    Args:
        pose: the camera's world pose (a batched ManiSkill pose must hold one pose).
        shift: translation ``(dx, dy, dz)`` in metres, world frame.
        orbit_deg: ``(yaw, pitch)`` in degrees.

    Returns:
        The moved pose (the input is not changed).
    """
    if isinstance(pose, Pose):
        pose = pose.sp
    matrix = pose.to_transformation_matrix()
    eye, forward, left = matrix[:3, 3], matrix[:3, 0], matrix[:3, 1]
    pivot = eye + max(float(-eye @ forward), MIN_PIVOT_DISTANCE) * forward
    yaw, pitch = np.deg2rad(np.asarray(orbit_deg, dtype=np.float64))
    rotation = _rotation(np.array([0.0, 0.0, 1.0]), yaw) * _rotation(left, pitch)
    moved = sapien.Pose(p=pivot) * rotation * sapien.Pose(p=-pivot) * pose
    moved.set_p(moved.p + np.asarray(shift, dtype=np.float32))
    return moved


def _render_parts(actor: Any) -> list:
    """The render-material carrying parts of every visual shape of a ManiSkill actor."""
    parts = []
    for entity in actor._objs:
        body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
        for shape in [] if body is None else body.render_shapes:
            parts.extend(getattr(shape, "parts", [shape]))
    return parts


def _check_length(name: str, value: Sequence[float] | None, n: int, what: str) -> None:
    if value is not None and len(value) != n:
        raise ValueError(f"{name} must be {what} ({n} values), got {value!r}")


def _check_light(
    direction: Sequence[float] | None, color: Sequence[float] | None
) -> tuple[list[float] | None, list[float] | None]:
    """The lighting options as float lists, checked (a direction must not be zero, colour
    factors must be >= 0)."""
    _check_length("light_direction", direction, 3, "(x, y, z)")
    _check_length("light_color", color, 3, "RGB")
    if direction is not None and not float(np.linalg.norm(np.asarray(direction, float))) > 0:
        raise ValueError(f"light_direction must be a non-zero vector, got {direction!r}")
    if color is not None and not all(float(c) >= 0 for c in color):
        raise ValueError(f"light_color factors must be >= 0, got {color!r}")
    return (
        None if direction is None else [float(c) for c in direction],
        None if color is None else [float(c) for c in color],
    )


class OODMixin:
    """Adds the OOD perturbation families (layout, object, scene, robot state, visual,
    camera, background) to a ManiSkill task."""

    # (centre xy, half extents xy) of the in-distribution spawn rectangle of the primary actor
    ood_spawn: ClassVar[tuple[tuple[float, float], tuple[float, float]]] = ((0.0, 0.0), (0.1, 0.1))
    # axes along which the layout ring may lie, and whether the other axis may also leave
    # the training range (tasks whose goal sits further along x shift sideways only)
    ood_ring_axes: ClassVar[tuple[int, ...]] = (0, 1)
    ood_free_axis_in_range: ClassVar[bool] = False
    supports_object_scale: ClassVar[bool] = False
    # the number of leading robot joints ``robot_init_noise`` perturbs (the Panda's arm)
    ood_arm_joints: ClassVar[int] = 7
    # the camera the camera options move (the one ManiSkillEnv reads as ``pixels``)
    ood_camera: ClassVar[str] = "base_camera"
    # its in-distribution view, (eye, look-at target, vertical field of view in radians);
    # None keeps ManiSkill's pose and field of view
    image_camera: ClassVar[
        tuple[tuple[float, float, float], tuple[float, float, float], float] | None
    ] = None

    def __init__(
        self,
        *args: Any,
        layout_scale: float = 1.0,
        object_scale: float = 1.0,
        mass_scale: float = 1.0,
        friction: float | None = None,
        num_distractors: int = 0,
        object_color: tuple[float, float, float, float] | None = None,
        light_scale: float = 1.0,
        light_direction: tuple[float, float, float] | None = None,
        light_color: tuple[float, float, float] | None = None,
        robot_init_noise: float = 0.0,
        camera_shift: tuple[float, float, float] | None = None,
        camera_orbit_deg: tuple[float, float] | None = None,
        table_color: tuple[float, float, float, float] | None = None,
        floor_color: tuple[float, float, float, float] | None = None,
        **kwargs: Any,
    ) -> None:
        if layout_scale < 1.0:
            raise ValueError(f"layout_scale must be >= 1 (1 = training layout), got {layout_scale}")
        if object_scale <= 0 or mass_scale <= 0:
            raise ValueError(
                f"object_scale and mass_scale must be > 0, got {object_scale}, {mass_scale}"
            )
        if object_scale != 1.0 and not self.supports_object_scale:
            raise ValueError(f"{type(self).__name__} does not support object_scale")
        if friction is not None and not friction > 0:
            raise ValueError(f"friction must be > 0, got {friction}")
        if num_distractors < 0:
            raise ValueError(f"num_distractors must be >= 0, got {num_distractors}")
        if not light_scale > 0:
            raise ValueError(f"light_scale must be > 0, got {light_scale}")
        if not robot_init_noise >= 0:
            raise ValueError(f"robot_init_noise must be >= 0 (radians), got {robot_init_noise!r}")
        light_direction, light_color = _check_light(light_direction, light_color)
        _check_length("object_color", object_color, 4, "RGBA")
        _check_length("table_color", table_color, 4, "RGBA")
        _check_length("floor_color", floor_color, 4, "RGBA")
        _check_length("camera_shift", camera_shift, 3, "(dx, dy, dz)")
        _check_length("camera_orbit_deg", camera_orbit_deg, 2, "(yaw, pitch)")
        self.ood_options = {
            "layout_scale": float(layout_scale),
            "object_scale": float(object_scale),
            "mass_scale": float(mass_scale),
            "friction": friction,
            "num_distractors": int(num_distractors),
            "object_color": None if object_color is None else [float(c) for c in object_color],
            "light_scale": float(light_scale),
            "light_direction": light_direction,
            "light_color": light_color,
            "robot_init_noise": float(robot_init_noise),
            "camera_shift": None if camera_shift is None else [float(c) for c in camera_shift],
            "camera_orbit_deg": (
                None if camera_orbit_deg is None else [float(c) for c in camera_orbit_deg]
            ),
            "table_color": None if table_color is None else [float(c) for c in table_color],
            "floor_color": None if floor_color is None else [float(c) for c in floor_color],
        }
        self.distractors: list = []
        super().__init__(*args, **kwargs)

    # --------------------------------------------------------------------------- task hooks
    def _ood_primary(self):
        raise NotImplementedError

    def _ood_movers(self) -> list:
        return [self._ood_primary()]

    def _ood_bodies(self) -> list:
        return [self._ood_primary()]

    def _ood_anchor_xy(self, env_idx: torch.Tensor) -> torch.Tensor:
        """The point whose spawn defines the layout (default: the primary actor), ``[b, 2]``."""
        return self._ood_primary().pose.p[env_idx, :2]

    def _ood_before_load(self) -> None:
        """Hook run before the task builds its scene (e.g. to scale object sizes)."""

    def _ood_background(self, option: str) -> Any:
        """The actor that ``option`` (``"table_color"`` or ``"floor_color"``) paints (default:
        the table or the ground of the task's ManiSkill ``TableSceneBuilder``)."""
        scene = getattr(self, "table_scene", None)
        if scene is None:
            raise ValueError(f"{type(self).__name__} has no table_scene for {option}")
        return scene.table if option == "table_color" else scene.ground

    # ------------------------------------------------------------------------------ cameras
    @property
    def _default_sensor_configs(self) -> Any:
        """The task's sensor configs, with the ``ood_camera`` set to the task's
        ``image_camera`` view (if any), then moved by the camera options."""
        configs = super()._default_sensor_configs
        shift, orbit = self.ood_options["camera_shift"], self.ood_options["camera_orbit_deg"]
        view = self.image_camera
        if view is None and shift is None and orbit is None:
            return configs
        configs = parse_camera_configs(configs)
        if self.ood_camera not in configs:
            raise ValueError(
                f"{type(self).__name__} has no camera {self.ood_camera!r} to move "
                f"(its cameras: {', '.join(configs)})"
            )
        camera = configs[self.ood_camera]
        if camera.mount is not None:
            raise ValueError(f"camera {self.ood_camera!r} is mounted; only fixed ones move")
        if view is not None:
            eye, target, fov = view
            camera = dataclasses.replace(
                camera, pose=sapien_utils.look_at(eye=eye, target=target), fov=fov
            )
        if shift is not None or orbit is not None:
            camera = dataclasses.replace(
                camera, pose=moved_camera_pose(camera.pose, shift or (0, 0, 0), orbit or (0, 0))
            )
        configs[self.ood_camera] = camera
        return list(configs.values())

    # ------------------------------------------------------------------------------ loading
    def _load_scene(self, options: dict) -> None:
        self._ood_before_load()
        super()._load_scene(options)
        self._ood_after_load()

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)
        self._ood_after_init(env_idx)

    def _ood_after_load(self) -> None:
        """Applies mass, friction and colour and builds distractors (after the task's scene)."""
        opts = self.ood_options
        for actor in self._ood_bodies():
            for body in actor._bodies:
                if opts["mass_scale"] != 1.0:
                    body.mass = body.mass * opts["mass_scale"]
                    body.inertia = np.asarray(body.inertia) * opts["mass_scale"]
                if opts["friction"] is not None:
                    material = sapien.physx.PhysxMaterial(opts["friction"], opts["friction"], 0.0)
                    for shape in body.get_collision_shapes():
                        shape.set_physical_material(material)
        if opts["object_color"] is not None:
            for actor in self._ood_bodies():
                for part in _render_parts(actor):
                    part.material.base_color = opts["object_color"]
        for option in ("table_color", "floor_color"):
            if opts[option] is None:
                continue
            # Table top and floor are textured: drop the texture so the colour shows. Each
            # load gets its own materials (the tables of other envs in the process keep theirs).
            for part in _render_parts(self._ood_background(option)):
                part.material.base_color_texture = None
                part.material.base_color = opts[option]
        self.distractors = [
            actors.build_cube(
                self.scene,
                half_size=DISTRACTOR_HALF_SIZE,
                color=DISTRACTOR_COLORS[i % len(DISTRACTOR_COLORS)],
                name=f"distractor_{i}",
                initial_pose=sapien.Pose(p=[0.3, 0.3 + 0.1 * i, DISTRACTOR_HALF_SIZE]),
            )
            for i in range(opts["num_distractors"])
        ]

    def _load_lighting(self, options: dict) -> None:
        """ManiSkill's default lighting (an ambient light, a key light along ``(1, 1, -1)``
        that casts the shadows, a fill light from above), scaled by ``light_scale``, tinted
        by ``light_color`` and with the key light along ``light_direction``; the task's own
        lighting where all three are at their defaults."""
        opts = self.ood_options
        k, direction, color = opts["light_scale"], opts["light_direction"], opts["light_color"]
        if k == 1.0 and direction is None and color is None:
            super()._load_lighting(options)
            return
        rgb = np.asarray(color or (1.0, 1.0, 1.0)) * k
        self.scene.set_ambient_light((0.3 * rgb).tolist())
        self.scene.add_directional_light(
            direction or [1, 1, -1],
            rgb.tolist(),
            shadow=self.enable_shadow,
            shadow_scale=5,
            shadow_map_size=2048,
        )
        self.scene.add_directional_light([0, 0, -1], rgb.tolist())

    # ------------------------------------------------------------------------ episode init
    def _ood_after_init(self, env_idx: torch.Tensor) -> None:
        """Applies the layout shift, places distractors and perturbs the robot's initial
        joints (after the task's own init, in that order: each draws from the seeded torch
        RNG only when its option is on, so the others draw what they drew without it)."""
        with torch.device(self.device):
            b = len(env_idx)
            if self.ood_options["layout_scale"] > 1.0:
                self._shift_layout(env_idx, b)
            if self.distractors:
                self._place_distractors(env_idx, b)
            if self.ood_options["robot_init_noise"] > 0:
                self._perturb_robot_init(env_idx, b)

    def _perturb_robot_init(self, env_idx: torch.Tensor, b: int) -> None:
        """Adds ``robot_init_noise`` Gaussian noise to the first ``ood_arm_joints`` joints of
        the initial qpos the task set, clipped to the joint limits, at rest (zero velocity)."""
        robot = self.agent.robot
        qpos = robot.get_qpos()[env_idx].clone()
        n = min(self.ood_arm_joints, qpos.shape[-1])
        qpos[:, :n] += self.ood_options["robot_init_noise"] * torch.randn(b, n)
        limits = robot.get_qlimits()[env_idx]  # [b, dof, 2]
        qpos = torch.minimum(torch.maximum(qpos, limits[..., 0]), limits[..., 1])
        self.agent.reset(qpos)

    def _shift_layout(self, env_idx: torch.Tensor, b: int) -> None:
        centre = torch.tensor(self.ood_spawn[0])
        half = torch.tensor(self.ood_spawn[1])
        scale = self.ood_options["layout_scale"]
        # Normalised coordinates u in [-s, s]^2 with max(|u_x|, |u_y|) >= 1: outside the
        # training rectangle, inside the one scaled by s.
        u = (torch.rand(b, 2) * 2 - 1) * (1.0 if self.ood_free_axis_in_range else scale)
        axes = torch.tensor(self.ood_ring_axes)
        axis = axes[torch.randint(len(axes), (b,))]
        sign = torch.where(torch.rand(b) < 0.5, -1.0, 1.0)
        edge = sign * (1.0 + torch.rand(b) * (scale - 1.0))
        u[torch.arange(b), axis] = edge
        target = centre + u * half
        shift = target - self._ood_anchor_xy(env_idx)
        for actor in self._ood_movers():
            p = actor.pose.p[env_idx].clone()
            p[:, :2] += shift
            actor.set_pose(Pose.create_from_pq(p=p, q=actor.pose.q[env_idx]))

    def _place_distractors(self, env_idx: torch.Tensor, b: int) -> None:
        anchor = self._ood_primary().pose.p[env_idx, :2]
        n = len(self.distractors)
        base_angle = torch.rand(b) * 2 * np.pi
        for i, d in enumerate(self.distractors):
            angle = base_angle + 2 * np.pi * i / n + (torch.rand(b) - 0.5) * (np.pi / n)
            radius = 0.07 + 0.05 * torch.rand(b)
            p = torch.zeros(b, 3)
            p[:, 0] = anchor[:, 0] + radius * torch.cos(angle)
            p[:, 1] = anchor[:, 1] + radius * torch.sin(angle)
            p[:, 2] = DISTRACTOR_HALF_SIZE
            d.set_pose(Pose.create_from_pq(p=p))
