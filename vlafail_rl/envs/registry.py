"""Tasks and their in-distribution (ID) and out-of-distribution (OOD) suites, by name.

A *task* is one of the six tabletop tasks; a *suite* is a named, seeded, deterministic
setting of it: ``id`` (the training distribution) or an OOD perturbation from one of its
families. Physical perturbations (layout, object, scene) are task options of
:mod:`vlafail_rl.envs.tasks`; actuation and sensing perturbations are TorchRL transforms
around the simulator (:mod:`vlafail_rl.envs.perturbations`), with their own seeded
generators, which :func:`~vlafail_rl.envs.make_env` appends to the
:class:`~vlafail_rl.envs.ManiSkillEnv`.

| suite | family | what changes |
|---|---|---|
| ``id`` | - | nothing: the training distribution |
| ``layout`` | layout | objects spawn outside the training region (ring out to 1.6x) |
| ``heavy`` | object | manipulated objects 4x heavier (density) |
| ``slippery`` | object | object friction 0.1 (default 0.3) |
| ``large`` | object | objects 1.25x larger (PickCube, PushCube, PullCube only) |
| ``distractors`` | scene | three free cubes around the manipulated object |
| ``obs-noise`` | sensing | Gaussian noise (std 0.01) on state observations |
| ``action-noise`` | actuation | Gaussian noise (std 0.25, normalised units) on actions |
| ``latency`` | actuation | actions applied 2 control steps late |
| ``recolor`` | visual | manipulated objects painted blue-green (``obs_mode="rgb"`` only) |
| ``dim`` | visual | scene lighting at 35% (``obs_mode="rgb"`` only) |
| ``camera-shift`` | camera | task camera moved by (0, 4, 3) cm (``obs_mode="rgb"`` only) |
| ``camera-orbit`` | camera | task camera orbited 20 deg yaw, 10 deg up (``obs_mode="rgb"`` only) |
| ``table-color`` | background | table painted slate blue, untextured (``obs_mode="rgb"`` only) |
| ``robot-init-mild`` | robot-state | arm joints' initial qpos + N(0, 0.1 rad) noise |
| ``robot-init`` | robot-state | arm joints' initial qpos + N(0, 0.2 rad) noise |
| ``light-side`` | visual | key light from a low side angle (``obs_mode="rgb"`` only) |
| ``light-warm`` | visual | orange-tinted lighting (``obs_mode="rgb"`` only) |
| ``pixel-noise`` | photometric | Gaussian pixel noise, std 12 of 255 (``obs_mode="rgb"`` only) |
| ``blur`` | photometric | Gaussian blur, sigma 2 pixels (``obs_mode="rgb"`` only) |
| ``jpeg`` | photometric | JPEG compression at quality 15 (``obs_mode="rgb"`` only) |

The visual, camera, background and photometric families (:data:`IMAGE_ONLY_FAMILIES`) change
nothing a state observation contains, nor the physics, so their suites are offered only to
image-observation envs (``list_suites(task, obs_mode="rgb")``). A moved camera is one pose for
every parallel env of a batch. The robot-state suites change the physical initial state: both
state and image observations see them. The photometric suites are transforms on ``pixels``
(:mod:`vlafail_rl.envs.photometric`), the others task options.

Both tables are open: :func:`register_task` adds any registered ManiSkill3 task (e.g. your
own ``@register_env`` class) and :func:`register_suite` any OOD setting (task keyword
arguments, ``sim_config`` overrides, observation/action noise, latency), from your own code;
the CLI imports such code with ``--plugin your.module``. Collection ships the specs to its
worker processes, so workers need not import your code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from vlafail_rl.envs.obs_modes import has_images

__all__ = [
    "IMAGE_ONLY_FAMILIES",
    "SUITES",
    "TASKS",
    "SuiteSpec",
    "TaskSpec",
    "check_jpeg_quality",
    "get_suite",
    "get_task",
    "image_camera",
    "list_suites",
    "register_suite",
    "register_task",
    "register_tasks",
]


@dataclass(frozen=True)
class TaskSpec:
    """One vlafail task.

    Attributes:
        name: the short name users pass (``"PickCube"``).
        env_id: the registered gymnasium id of the vlafail task class.
        class_name: the task class in :mod:`vlafail_rl.envs.tasks.tabletop`, or None for a
            task registered with :func:`register_task` (its ``env_id`` is used as it is).
        base_env_id: the ManiSkill task it extends (also the motion planner's task name).
        episode_length: fixed episode length T in control steps (a multiple of R).
        control_mode: the default control mode of policies and demonstrations.
        supports_object_scale: whether the ``large`` suite exists for it.
        suite_kwargs: the task keyword arguments the physical OOD suites may pass (layout,
            mass, friction, ...); None: all (the vlafail task classes take them all).
    """

    name: str
    env_id: str
    class_name: str | None
    base_env_id: str
    episode_length: int
    control_mode: str
    supports_object_scale: bool = False
    suite_kwargs: frozenset[str] | None = None

    @property
    def horizon(self) -> int:
        """The episode length (its name before the chunk length and the episode length got
        one word each)."""
        return self.episode_length


IMAGE_ONLY_FAMILIES: frozenset[str] = frozenset({"visual", "camera", "background", "photometric"})
"""Suite families only images see (no change to physics or state): need an ``obs_mode`` with
images (``"rgb"`` or ``"rgb+state"``)."""


@dataclass(frozen=True)
class SuiteSpec:
    """One named ID or OOD setting; ``task_kwargs`` go to the task class.

    The noise, latency and photometric fields are applied by the transforms of
    :func:`vlafail_rl.envs.perturbations.suite_transforms` (0 or None: off).
    """

    name: str
    family: str
    description: str
    task_kwargs: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    obs_noise_std: float = 0.0
    action_noise_std: float = 0.0
    action_latency: int = 0
    sim_config: MappingProxyType = field(default_factory=lambda: MappingProxyType({}))
    """ManiSkill ``sim_config`` overrides (e.g. ``{"sim_freq": 50}``), passed to ``gym.make``."""
    tasks: frozenset[str] | None = None
    """The tasks it applies to (None: every task whose ``suite_kwargs`` allow its kwargs)."""
    pixel_noise_std: float = 0.0
    """Gaussian noise on the ``pixels`` (uint8 units, rounded and clipped to 0..255)."""
    blur_sigma: float = 0.0
    """Gaussian blur of the ``pixels``, standard deviation in pixels."""
    jpeg_quality: int | None = None
    """JPEG compression of the ``pixels`` at this quality (1..100; None: none)."""
    language: str | None = None
    """A language suite's rule (:data:`~vlafail_rl.envs.instructions.LANGUAGE_RULES`): what
    the instruction of an instruction-conditioned policy becomes; nothing else changes."""

    @property
    def perturbs(self) -> bool:
        """Whether it perturbs observations or actions (noise, latency, photometric) or the
        instruction: such a suite needs the transforms :func:`~vlafail_rl.envs.make_env`
        appends (the simulator alone does not apply it)."""
        return (
            self.obs_noise_std > 0
            or self.action_noise_std > 0
            or self.action_latency > 0
            or self.pixel_noise_std > 0
            or self.blur_sigma > 0
            or self.jpeg_quality is not None
            or self.language is not None
        )

    def perturbation_summary(self) -> str:
        """Its non-zero perturbation fields, ``"name=value, ..."`` (for messages)."""
        fields = (
            "obs_noise_std",
            "action_noise_std",
            "action_latency",
            "pixel_noise_std",
            "blur_sigma",
            "jpeg_quality",
            "language",
        )
        values = {f: getattr(self, f) for f in fields}
        return ", ".join(f"{f}={v}" for f, v in values.items() if v)

    @property
    def is_id(self) -> bool:
        return self.family == "id"

    @property
    def image_only(self) -> bool:
        """Whether only image observations see it (its family is in IMAGE_ONLY_FAMILIES)."""
        return self.family in IMAGE_ONLY_FAMILIES

    def offered_to(self, obs_mode: str) -> bool:
        """Whether envs with ``obs_mode`` observations may run it (image-only suites need
        images: ``"rgb"`` or ``"rgb+state"``)."""
        return not self.image_only or has_images(obs_mode)

    def applies_to(self, task: TaskSpec) -> bool:
        if self.tasks is not None and task.name not in self.tasks:
            return False
        if self.language is not None:
            from vlafail_rl.envs.instructions import TASK_INSTRUCTIONS

            return task.name in TASK_INSTRUCTIONS
        if task.suite_kwargs is not None and not set(self.task_kwargs) <= task.suite_kwargs:
            return False
        return self.name != "large" or task.supports_object_scale


def check_jpeg_quality(quality: int | None) -> None:
    """Raises ValueError unless ``quality`` is None or an int in 1..100."""
    if quality is None:
        return
    if isinstance(quality, bool) or not isinstance(quality, int) or not 1 <= quality <= 100:
        raise ValueError(f"jpeg_quality must be an int in 1..100 (or None), got {quality!r}")


def _spec(name: str, episode_length: int, mode: str, scale: bool = False) -> TaskSpec:
    return TaskSpec(
        name=name,
        env_id=f"VLAFail-{name}-v1",
        class_name=f"VLAFail{name}",
        base_env_id=f"{name}-v1",
        episode_length=episode_length,
        control_mode=mode,
        supports_object_scale=scale,
    )


# Horizons exceed the motion-planned demonstrations (seen: PickCube <= 74 steps, StackCube
# <= 107, PushCube <= 72, PullCube <= 79, LiftPegUpright <= 183, PegInsertionSide <= 178,
# PlaceSphere <= 137 on seeds 0-9).
# The peg tasks need rotation, so their policies act in pd_ee_delta_pose.
_TASKS: dict[str, TaskSpec] = dict(
    {
        t.name: t
        for t in (
            _spec("PickCube", 96, "pd_ee_delta_pos", scale=True),
            _spec("StackCube", 144, "pd_ee_delta_pos"),
            _spec("PushCube", 96, "pd_ee_delta_pos", scale=True),
            _spec("PullCube", 96, "pd_ee_delta_pos", scale=True),
            _spec("LiftPegUpright", 240, "pd_ee_delta_pose"),
            _spec("PegInsertionSide", 240, "pd_ee_delta_pose"),
            _spec("PlaceSphere", 144, "pd_ee_delta_pos"),
        )
    }
)
TASKS: MappingProxyType[str, TaskSpec] = MappingProxyType(_TASKS)
"""The registered tasks by name (a read-only view; :func:`register_task` adds to it)."""


LIGHT_SIDE_DIRECTION = (0.0, 1.0, -0.25)
"""``light-side``'s key light: shining along +y, 14 degrees below the horizontal (ManiSkill's
default key light shines along (1, 1, -1), 35 degrees below it)."""
LIGHT_WARM_COLOR = (1.0, 0.65, 0.35)
"""``light-warm``'s RGB factors on every light (orange, like a tungsten lamp)."""


def _suite(name: str, family: str, description: str, **kw: Any) -> SuiteSpec:
    task_kwargs = MappingProxyType(kw.pop("task_kwargs", {}))
    return SuiteSpec(name, family, description, task_kwargs, **kw)


_SUITES: dict[str, SuiteSpec] = dict(
    {
        s.name: s
        for s in (
            _suite("id", "id", "the training distribution"),
            _suite(
                "layout",
                "layout",
                "objects spawn outside the training region (ring out to 1.6x)",
                task_kwargs={"layout_scale": 1.6},
            ),
            _suite("heavy", "object", "objects 4x heavier", task_kwargs={"mass_scale": 4.0}),
            _suite("slippery", "object", "object friction 0.1", task_kwargs={"friction": 0.1}),
            _suite("large", "object", "objects 1.25x larger", task_kwargs={"object_scale": 1.25}),
            _suite(
                "distractors",
                "scene",
                "three free cubes around the manipulated object",
                task_kwargs={"num_distractors": 3},
            ),
            _suite("obs-noise", "sensing", "state observation noise std 0.01", obs_noise_std=0.01),
            _suite(
                "action-noise",
                "actuation",
                "action noise std 0.25 (normalised)",
                action_noise_std=0.25,
            ),
            _suite(
                "latency", "actuation", "actions applied 2 control steps late", action_latency=2
            ),
            _suite(
                "recolor",
                "visual",
                "manipulated objects painted blue-green (images only)",
                task_kwargs={"object_color": (0.1, 0.6, 0.7, 1.0)},
            ),
            _suite(
                "dim",
                "visual",
                "scene lighting at 35% (images only)",
                task_kwargs={"light_scale": 0.35},
            ),
            _suite(
                "camera-shift",
                "camera",
                "task camera moved 4 cm sideways and 3 cm up (images only)",
                task_kwargs={"camera_shift": (0.0, 0.04, 0.03)},
            ),
            _suite(
                "camera-orbit",
                "camera",
                "task camera orbited 20 deg yaw, 10 deg up (images only)",
                task_kwargs={"camera_orbit_deg": (20.0, 10.0)},
            ),
            _suite(
                "table-color",
                "background",
                "table painted slate blue, untextured (images only)",
                task_kwargs={"table_color": (0.2, 0.25, 0.4, 1.0)},
            ),
            _suite(
                "robot-init-mild",
                "robot-state",
                "arm joints start with N(0, 0.1 rad) noise on their initial qpos",
                task_kwargs={"robot_init_noise": 0.1},
            ),
            _suite(
                "robot-init",
                "robot-state",
                "arm joints start with N(0, 0.2 rad) noise on their initial qpos",
                task_kwargs={"robot_init_noise": 0.2},
            ),
            _suite(
                "light-side",
                "visual",
                "key light from a low side angle (images only)",
                task_kwargs={"light_direction": LIGHT_SIDE_DIRECTION},
            ),
            _suite(
                "light-warm",
                "visual",
                "orange-tinted lighting (images only)",
                task_kwargs={"light_color": LIGHT_WARM_COLOR},
            ),
            _suite(
                "pixel-noise",
                "photometric",
                "Gaussian pixel noise, std 12 of 255 (images only)",
                pixel_noise_std=12.0,
            ),
            _suite(
                "blur", "photometric", "Gaussian blur, sigma 2 pixels (images only)", blur_sigma=2.0
            ),
            _suite(
                "jpeg",
                "photometric",
                "JPEG compression at quality 15 (images only)",
                jpeg_quality=15,
            ),
            _suite(
                "lang-paraphrase",
                "language",
                "a paraphrase of the instruction never trained on",
                language="paraphrase",
            ),
            _suite(
                "lang-synonyms",
                "language",
                "the ID instruction with words swapped for unseen synonyms",
                language="synonyms",
            ),
            _suite(
                "lang-other-task",
                "language",
                "another task's ID instruction (the scene is unchanged)",
                language="other-task",
            ),
            _suite("lang-empty", "language", "an empty instruction", language="empty"),
            _suite(
                "lang-garbled",
                "language",
                "the ID instruction garbled (words reversed, each spelled backwards)",
                language="garbled",
            ),
        )
    }
)
SUITES: MappingProxyType[str, SuiteSpec] = MappingProxyType(_SUITES)
"""The registered suites by name (a read-only view; :func:`register_suite` adds to it)."""


def register_task(
    name: str,
    env_id: str,
    episode_length: int,
    control_mode: str,
    *,
    base_env_id: str | None = None,
    supports_object_scale: bool = False,
    suite_kwargs: tuple[str, ...] | frozenset[str] = (),
    replace: bool = False,
) -> TaskSpec:
    """Adds a ManiSkill3 task under ``name`` (e.g. one of ManiSkill's own, or your class
    registered with ``mani_skill.utils.registration.register_env``).

    Args:
        name: the short name to pass to the CLI, the pipeline and :class:`ManiSkillEnv`.
        env_id: its gymnasium id (``"PokeCube-v1"``).
        episode_length: fixed episode length T in control steps (a multiple of R).
        control_mode: the control mode policies and demonstrations use.
        base_env_id: the task whose motion planner makes its demos (default ``env_id``).
        supports_object_scale: whether the ``large`` suite applies.
        suite_kwargs: the task keyword arguments your class accepts, so that only suites
            passing those apply (the built-in physical suites pass ``layout_scale``,
            ``mass_scale``, ``friction``, ``object_scale``, ``num_distractors``,
            ``robot_init_noise``); the actuation/sensing and photometric suites need none and
            always apply.
        replace: allow replacing a registered task of that name.

    Example:
        >>> spec = register_task("PokeCube", "PokeCube-v1", 96, "pd_ee_delta_pos")
        >>> list_suites("PokeCube")
        ['id', 'obs-noise', 'action-noise', 'latency']
        >>> unregister_task("PokeCube")
    """
    if name in _TASKS and not replace:
        raise ValueError(f"a task named {name!r} is registered already (pass replace=True)")
    if (
        isinstance(episode_length, bool)
        or not isinstance(episode_length, int)
        or episode_length < 1
    ):
        raise ValueError(f"episode_length must be a positive int, got {episode_length!r}")
    spec = TaskSpec(
        name=name,
        env_id=env_id,
        class_name=None,
        base_env_id=base_env_id or env_id,
        episode_length=episode_length,
        control_mode=control_mode,
        supports_object_scale=supports_object_scale,
        suite_kwargs=frozenset(suite_kwargs),
    )
    _TASKS[name] = spec
    return spec


def unregister_task(name: str) -> None:
    """Removes a task added with :func:`register_task` (the built-in ones stay)."""
    if name in _TASKS and _TASKS[name].class_name is None:
        del _TASKS[name]


def register_suite(
    name: str,
    family: str,
    description: str,
    *,
    task_kwargs: dict[str, Any] | None = None,
    sim_config: dict[str, Any] | None = None,
    obs_noise_std: float = 0.0,
    action_noise_std: float = 0.0,
    action_latency: int = 0,
    pixel_noise_std: float = 0.0,
    blur_sigma: float = 0.0,
    jpeg_quality: int | None = None,
    tasks: tuple[str, ...] | None = None,
    language: str | None = None,
    replace: bool = False,
) -> SuiteSpec:
    """Adds an OOD setting under ``name`` (a deterministic, seeded perturbation).

    Args:
        name: the suite's name (``--suite name``).
        family: its failure family (``"layout"``, ``"object"``, ``"scene"``,
            ``"robot-state"``, ``"sensing"``, ``"actuation"``, ``"visual"``, ``"camera"``,
            ``"background"``, ``"photometric"`` or your own; those in
            :data:`IMAGE_ONLY_FAMILIES` are offered to image observations only).
        description: one line for ``vlafail suites`` and the report.
        task_kwargs: keyword arguments of the task class (e.g. ``{"mass_scale": 2.0}``).
        sim_config: ManiSkill ``sim_config`` overrides for ``gym.make``.
        obs_noise_std, action_noise_std, action_latency: perturbations applied around the
            simulator by the transforms :func:`~vlafail_rl.envs.make_env` appends
            (:mod:`vlafail_rl.envs.perturbations`), with their own seeded generators.
        pixel_noise_std, blur_sigma, jpeg_quality: photometric corruptions of the camera
            images (:mod:`vlafail_rl.envs.photometric`; use an image-only family for them).
        tasks: the tasks it applies to (None: all whose accepted kwargs allow it).
        language: a language suite's rule
            (:data:`~vlafail_rl.envs.instructions.LANGUAGE_RULES`): what the instruction of an
            instruction-conditioned policy becomes.
        replace: allow replacing a registered suite of that name.

    Example:
        >>> s = register_suite("stiff", "actuation", "actions applied 4 steps late",
        ...                    action_latency=4)
        >>> "stiff" in list_suites("PickCube")
        True
        >>> unregister_suite("stiff")
    """
    if name in _SUITES and not replace:
        raise ValueError(f"a suite named {name!r} is registered already (pass replace=True)")
    if family == "id":
        raise ValueError("family 'id' is the training distribution's; choose an OOD family")
    for label, value in (
        ("obs_noise_std", obs_noise_std),
        ("action_noise_std", action_noise_std),
        ("pixel_noise_std", pixel_noise_std),
        ("blur_sigma", blur_sigma),
    ):
        if not value >= 0:
            raise ValueError(f"{label} must be >= 0, got {value!r}")
    check_jpeg_quality(jpeg_quality)
    if (
        isinstance(action_latency, bool)
        or not isinstance(action_latency, int)
        or action_latency < 0
    ):
        raise ValueError(f"action_latency must be an int >= 0, got {action_latency!r}")
    from vlafail_rl.envs.instructions import LANGUAGE_RULES

    if language is not None and language not in LANGUAGE_RULES:
        raise ValueError(f"language must be one of {list(LANGUAGE_RULES)}, got {language!r}")
    spec = SuiteSpec(
        name,
        family,
        description,
        MappingProxyType(dict(task_kwargs or {})),
        obs_noise_std,
        action_noise_std,
        action_latency,
        MappingProxyType(dict(sim_config or {})),
        None if tasks is None else frozenset(tasks),
        float(pixel_noise_std),
        float(blur_sigma),
        jpeg_quality,
        language,
    )
    _SUITES[name] = spec
    return spec


_BUILTIN_SUITES = frozenset(_SUITES)


def unregister_suite(name: str) -> None:
    """Removes a suite added with :func:`register_suite` (the built-in ones stay)."""
    if name not in _BUILTIN_SUITES:
        _SUITES.pop(name, None)


def get_task(name: str | TaskSpec) -> TaskSpec:
    """The task called ``name`` (e.g. ``"PickCube"``; ``"PickCube-v1"`` is accepted too); a
    :class:`TaskSpec` is returned as it is (worker processes get specs, not names).

    Raises:
        ValueError: naming the valid tasks.
    """
    if isinstance(name, TaskSpec):
        return name
    if name in _TASKS:
        return _TASKS[name]
    key = name.removeprefix("VLAFail-").removesuffix("-v1")
    if key not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[key]


def list_suites(task: str | TaskSpec, obs_mode: str = "state", language: bool = False) -> list[str]:
    """Names of the suites available for ``task`` with ``obs_mode`` observations (``id`` first).

    The language suites are listed only with ``language=True`` (for an
    instruction-conditioned policy; a policy without language would see the ID episode).
    """
    spec = get_task(task)
    return [
        s
        for s, suite in SUITES.items()
        if suite.applies_to(spec)
        and suite.offered_to(obs_mode)
        and (language or suite.language is None)
    ]


def _image_only_message(suite: SuiteSpec, obs_mode: str) -> str:
    return (
        f"suite {suite.name!r} changes only what cameras see: {suite.family} suites need "
        f"obs_mode='rgb', not {obs_mode!r} (or 'rgb+state': the image and the full state)"
    )


def get_suite(task: str | TaskSpec, suite: str | SuiteSpec, obs_mode: str = "state") -> SuiteSpec:
    """The suite called ``suite`` of ``task`` (a :class:`SuiteSpec` is checked and returned).

    Raises:
        ValueError: naming the valid suites of that task (the suites of the image-only
            families, :data:`IMAGE_ONLY_FAMILIES`, need ``obs_mode="rgb"``).
    """
    if isinstance(suite, SuiteSpec):
        if not suite.offered_to(obs_mode):
            raise ValueError(_image_only_message(suite, obs_mode))
        return suite
    valid = list_suites(task, obs_mode, language=True)
    if suite not in valid:
        known = SUITES.get(suite)
        if known is not None and known.language is not None:
            from vlafail_rl.envs.instructions import TASK_INSTRUCTIONS

            raise ValueError(
                f"language suite {suite!r} needs a task with instructions, and {task!r} has "
                f"none; tasks with instructions: {', '.join(sorted(TASK_INSTRUCTIONS))}"
            )
        if (
            known is not None
            and not known.offered_to(obs_mode)
            and known.applies_to(get_task(task))
        ):
            raise ValueError(
                f"{_image_only_message(known, obs_mode)}; valid suites: {', '.join(valid)}"
            )
        what = "unknown suite" if known is None else "suite"
        verb = "for" if known is None else "does not apply to"
        raise ValueError(f"{what} {suite!r} {verb} task {task!r}; valid suites: {', '.join(valid)}")
    return SUITES[suite]


def image_camera(task: str | TaskSpec) -> list | None:
    """The in-distribution camera view of ``task``'s image observations, ``[eye, target,
    fov]`` (lists and radians, JSON-ready), or None where the task keeps ManiSkill's camera
    (tasks added with :func:`register_task` do)."""
    spec = get_task(task)
    if spec.class_name is None:
        return None
    from vlafail_rl.envs.tasks import tabletop

    view = getattr(tabletop, spec.class_name).image_camera
    return None if view is None else [list(view[0]), list(view[1]), float(view[2])]


def register_tasks() -> None:
    """Registers the vlafail task classes with ManiSkill/gymnasium (idempotent, explicit).

    Importing :mod:`vlafail_rl.envs` registers nothing; the environment constructors call this.
    """
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    from vlafail_rl.envs.tasks import tabletop

    for spec in TASKS.values():
        if spec.class_name is not None and spec.env_id not in REGISTERED_ENVS:
            register_env(spec.env_id, max_episode_steps=spec.episode_length)(
                getattr(tabletop, spec.class_name)
            )
