"""The vlafail tabletop tasks: ManiSkill3 tasks with out-of-distribution options.

Each class is the ManiSkill task unchanged at default options (the in-distribution suite) plus
:class:`~vlafail_rl.envs.tasks.ood.OODMixin`'s perturbation families. They are registered
under ``VLAFail-<Task>-v1`` by :func:`register_tasks`, with ``max_episode_steps`` equal to the
fixed vlafail horizon (long enough for the motion-planned demonstrations, which ManiSkill's own
limits are not). All need only ManiSkill's bundled assets (primitives and the Panda).
"""

from __future__ import annotations

from mani_skill.envs.tasks.tabletop.lift_peg_upright import LiftPegUprightEnv
from mani_skill.envs.tasks.tabletop.peg_insertion_side import PegInsertionSideEnv
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.envs.tasks.tabletop.place_sphere import PlaceSphereEnv
from mani_skill.envs.tasks.tabletop.pull_cube import PullCubeEnv
from mani_skill.envs.tasks.tabletop.push_cube import PushCubeEnv
from mani_skill.envs.tasks.tabletop.stack_cube import StackCubeEnv

from vlafail_rl.envs.tasks.ood import OODMixin

# ManiSkill's base_camera position for these tasks, narrowed from 90 deg to 0.8 rad (46 deg)
# and aimed at the tabletop workspace: at 64 x 64 a 4 cm cube covers about 5 x 5 pixels
# instead of 2 x 2, and an image encoder reads its position from a held-out first frame to
# about 1 cm instead of 3 (docs/envs.md, RGB observations, "The camera").
WORKSPACE_CAMERA = ((0.3, 0.0, 0.6), (-0.03, 0.0, 0.06), 0.8)

__all__ = [
    "VLAFailLiftPegUpright",
    "VLAFailPegInsertionSide",
    "VLAFailPickCube",
    "VLAFailPlaceSphere",
    "VLAFailPullCube",
    "VLAFailPushCube",
    "VLAFailStackCube",
]


class VLAFailPickCube(OODMixin, PickCubeEnv):
    """Pick up a cube and move it to a goal position (precision).

    **Randomizations:**
    - the cube's xy in [-0.1, 0.1]^2 and its yaw in [0, 2 pi);
    - the goal's xy in [-0.1, 0.1]^2 and height in [0.02, 0.32] (on top of the cube half size);
    - OOD (layout): the cube spawns in the ring out to ``layout_scale`` x 0.1 (goal unchanged);
    - OOD (object): cube size x ``object_scale``, mass x ``mass_scale``, ``friction``;
    - OOD (scene): ``num_distractors`` cubes around the cube.
    - OOD (robot state): the arm's initial joints (the rest pose + N(0, 0.02) per joint) +
      N(0, ``robot_init_noise``), clipped to the joint limits;

    **Success Conditions:**
    - the cube is within 0.025 m of the goal and the robot is static.
    """

    supports_object_scale = True
    image_camera = WORKSPACE_CAMERA

    def _ood_before_load(self) -> None:
        # PickCubeEnv.__init__ sets the size from its config; scale that size at every load
        # (every reset rebuilds the scene), never the already scaled one.
        if not hasattr(self, "_config_half_size"):
            self._config_half_size = self.cube_half_size
        self.cube_half_size = self._config_half_size * self.ood_options["object_scale"]

    def _ood_primary(self):
        return self.cube


class VLAFailStackCube(OODMixin, StackCubeEnv):
    """Stack the red cube A on the green cube B (multi-stage: pick, place, release).

    **Randomizations:**
    - a shared xy offset in [-0.1, 0.1]^2; both cubes placed without overlap within
      [-0.1, 0.1] x [-0.2, 0.2] around it, each with a random yaw;
    - OOD (layout): both cubes shifted together so that their midpoint lies in the ring out
      to ``layout_scale`` x the shared-offset square [-0.1, 0.1]^2;
    - OOD (object): mass x ``mass_scale`` and ``friction`` of both cubes (size is fixed);
    - OOD (scene): ``num_distractors`` cubes around cube A.
    - OOD (robot state): the arm's initial joints (the rest pose + N(0, 0.02) per joint) +
      N(0, ``robot_init_noise``), clipped to the joint limits;

    **Success Conditions:**
    - cube A rests on cube B (xy offset within the cubes' half diagonal + 0.005 m, height
      offset 0.04 +- 0.005 m), cube A is static and not grasped.
    """

    def _ood_primary(self):
        return self.cubeA

    def _ood_anchor_xy(self, env_idx):
        return (self.cubeA.pose.p[env_idx, :2] + self.cubeB.pose.p[env_idx, :2]) / 2

    def _ood_movers(self) -> list:
        return [self.cubeA, self.cubeB]

    def _ood_bodies(self) -> list:
        return [self.cubeA, self.cubeB]


class _CubeGoalTask(OODMixin):
    """Shared hooks of PushCube and PullCube (a cube and a goal region placed relative to it)."""

    supports_object_scale = True
    ood_ring_axes = (1,)  # the goal lies along x: shift sideways so it stays reachable
    ood_free_axis_in_range = True

    def _ood_before_load(self) -> None:
        self.cube_half_size = type(self).cube_half_size * self.ood_options["object_scale"]

    def _ood_primary(self):
        return self.obj

    def _ood_movers(self) -> list:
        return [self.obj, self.goal_region]


class VLAFailPushCube(_CubeGoalTask, PushCubeEnv):
    """Push a cube into a goal region in front of it (contact-rich, non-prehensile).

    **Randomizations:**
    - the cube's xy in [-0.1, 0.1]^2; the goal region 0.2 m further along +x;
    - OOD (layout): cube and goal shifted sideways together so that the cube's |y| lies in
      [0.1, ``layout_scale`` x 0.1] (x stays in the training range, keeping the goal reachable);
    - OOD (object): cube size x ``object_scale``, mass x ``mass_scale``, ``friction``;
    - OOD (scene): ``num_distractors`` cubes around the cube.
    - OOD (robot state): the arm's initial joints (the rest pose + N(0, 0.02) per joint) +
      N(0, ``robot_init_noise``), clipped to the joint limits;

    **Success Conditions:**
    - the cube's xy is within the goal radius (0.1 m) and it stays on the table.
    """

    image_camera = WORKSPACE_CAMERA


class VLAFailPullCube(_CubeGoalTask, PullCubeEnv):
    """Pull a cube back into a goal region behind it (contact-rich, non-prehensile).

    **Randomizations:**
    - the cube's xy in [-0.1, 0.1]^2; the goal region 0.2 m along -x;
    - OOD (layout): cube and goal shifted sideways together so that the cube's |y| lies in
      [0.1, ``layout_scale`` x 0.1] (x stays in the training range);
    - OOD (object): cube size x ``object_scale``, mass x ``mass_scale``, ``friction``;
    - OOD (scene): ``num_distractors`` cubes around the cube.
    - OOD (robot state): the arm's initial joints (the rest pose + N(0, 0.02) per joint) +
      N(0, ``robot_init_noise``), clipped to the joint limits;

    **Success Conditions:**
    - the cube's xy is within the goal radius (0.1 m).
    """


class VLAFailLiftPegUpright(OODMixin, LiftPegUprightEnv):
    """Lift a peg lying on the table and stand it upright (re-orientation).

    **Randomizations:**
    - the peg's xy in [-0.1, 0.1]^2, lying flat along a fixed axis;
    - OOD (layout): the peg spawns in the ring out to ``layout_scale`` x 0.1;
    - OOD (object): mass x ``mass_scale`` and ``friction`` (size is fixed);
    - OOD (scene): ``num_distractors`` cubes around the peg.
    - OOD (robot state): the arm's initial joints (the rest pose + N(0, 0.02) per joint) +
      N(0, ``robot_init_noise``), clipped to the joint limits;

    **Success Conditions:**
    - the peg stands upright (its tilt within 0.08 rad of vertical) at the resting height of its
      half length (+- 0.005 m).
    """

    def _ood_primary(self):
        return self.peg


class VLAFailPegInsertionSide(OODMixin, PegInsertionSideEnv):
    """Insert a peg sideways into a hole in a box (high precision, contact-rich).

    **Randomizations:**
    - peg half length in [0.085, 0.125] and radius in [0.015, 0.025] (a new peg and box are
      built at every reset with one env); hole clearance 0.003 m;
    - the peg's xy in [-0.1, 0.1] x [-0.3, 0] with yaw pi/2 +- pi/3; the box's xy in
      [-0.05, 0.05] x [0.2, 0.4] with yaw pi/2 +- pi/8;
    - OOD (layout): the peg spawns in the ring out to ``layout_scale`` x its spawn rectangle;
    - OOD (object): peg mass x ``mass_scale`` and ``friction`` (sizes stay task-randomised);
    - OOD (scene): ``num_distractors`` cubes around the peg.
    - OOD (robot state): the arm's initial joints (the rest pose + N(0, 0.02) per joint) +
      N(0, ``robot_init_noise``), clipped to the joint limits;

    **Success Conditions:**
    - the peg's head is inside the hole: at least 0.015 m deep, within the hole radius.
    """

    ood_spawn = ((0.0, -0.15), (0.1, 0.15))

    def _ood_primary(self):
        return self.peg


class VLAFailPlaceSphere(OODMixin, PlaceSphereEnv):
    """Pick up a ball and drop it into a small shallow bin (a round object that rolls).

    **Randomizations:**
    - the ball's xy in [-0.1, -0.05] x [-0.1, 0.1]; the bin's xy in [0, 0.1] x [-0.1, 0.1];
    - OOD (layout): the ball shifted sideways so that its |y| lies in
      [0.1, ``layout_scale`` x 0.1] (x stays in the training range, clear of the bin);
    - OOD (object): the ball's mass x ``mass_scale`` and ``friction`` (size is fixed);
    - OOD (scene): ``num_distractors`` cubes around the ball.
    - OOD (robot state): the arm's initial joints (the rest pose + N(0, 0.02) per joint) +
      N(0, ``robot_init_noise``), clipped to the joint limits;

    **Success Conditions:**
    - the ball rests in the bin (xy within 0.005 m of the bin's centre, on its floor), is
      static and not grasped.
    """

    ood_spawn = ((-0.075, 0.0), (0.025, 0.1))
    ood_ring_axes = (1,)  # sideways only: along x the ball would reach the bin
    ood_free_axis_in_range = True

    def _ood_primary(self):
        return self.obj
