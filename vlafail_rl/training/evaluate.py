"""Success rate of a policy over real rollouts of a task suite."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from vlafail_rl._progress import progress as progress_bar
from vlafail_rl.envs import ChunkConfig, make_env
from vlafail_rl.envs.layout import ActionLayout
from vlafail_rl.envs.obs_modes import has_images
from vlafail_rl.policies.flow import FlowPolicy, NoiseMode
from vlafail_rl.policies.interface import ChunkedPolicy, conditioning_of, obs_mode_of
from vlafail_rl.policies.module import FlowPolicyActor, as_chunked_policy

__all__ = ["SuccessRate", "evaluate_success"]


@dataclass(frozen=True)
class SuccessRate:
    """Successes over ``episodes`` rollouts, and where the failures stopped.

    ``failures_meeting`` maps each of the task's own success conditions (ManiSkill's
    ``evaluate()`` entries, e.g. PickCube's ``is_grasped``) to the number of failed episodes
    that met it at the horizon: all failures holding the cube, none placing it, says the
    policy grasps but does not carry it to the goal.
    """

    task: str
    suite: str
    episodes: int
    successes: int
    failures_meeting: dict[str, int] = field(default_factory=dict)

    @property
    def rate(self) -> float:
        return self.successes / self.episodes

    @property
    def failures(self) -> int:
        return self.episodes - self.successes

    def describe_failures(self) -> str:
        """One line, e.g. ``"12 of 40 failed; at the horizon, of them: is_grasped 12,
        is_obj_placed 0"``."""
        head = f"{self.failures} of {self.episodes} failed"
        if not self.failures or not self.failures_meeting:
            return head
        met = ", ".join(f"{name} {n}" for name, n in self.failures_meeting.items())
        return f"{head}; at the horizon, of them: {met}"


def evaluate_success(
    policy: FlowPolicy | ChunkedPolicy,
    task: str,
    suite: str = "id",
    episodes: int = 50,
    seed: int = 10_000,
    noise: NoiseMode = "fixed",
    control_mode: str | None = None,
    progress: bool = False,
    render_backend: str | None = None,
    action_layout: ActionLayout | None = None,
) -> SuccessRate:
    """Runs ``episodes`` fixed-horizon rollouts and counts success at the horizon.

    The evaluation seeds (``seed`` onwards) are disjoint from the demonstration seeds (which
    start at 0) by default. A policy with an image encoder (``config.image_size > 0``) is
    evaluated in ``make_env(..., obs_mode="rgb")``, whose camera images the actor resizes to
    the policy's ``image_size``; ``render_backend`` defaults to ``"cpu"`` there (SAPIEN's
    renderer on any Vulkan device, lavapipe included) and to ``"none"`` for state policies.
    Any :class:`~vlafail_rl.policies.ChunkedPolicy` works (an image policy reads ``pixels``).
    ``control_mode`` and ``action_layout`` are the ones the policy acts in on ``task``
    (:func:`~vlafail_rl.policies.checkpoint.trained_control_mode`,
    :func:`~vlafail_rl.policies.checkpoint.trained_action_layout`).
    """
    c = as_chunked_policy(policy)
    obs_mode = obs_mode_of(c)  # "rgb" for an image policy, "rgb+state" where it says so
    if render_backend is None:
        render_backend = "cpu" if has_images(obs_mode) else "none"
    env = make_env(  # the ManiSkillEnv plus the suite's noise/latency transforms
        task,
        suite,
        chunk=ChunkConfig(c.chunk_length, c.executed),
        seed=seed,
        control_mode=control_mode,
        action_layout=action_layout,
        obs_mode=obs_mode,
        render_backend=render_backend,
        conditioning=conditioning_of(c),
    )
    actor = FlowPolicyActor(c, noise=noise, features=False)
    queries = env.episode_length // c.executed
    base = getattr(env, "base_env", env)  # the ManiSkillEnv under the suite's transforms
    successes = 0
    meeting: dict[str, int] = {}
    if hasattr(policy, "eval"):
        policy.eval()
    try:
        for _ in progress_bar(
            range(episodes), desc=f"eval {task}/{suite}", enabled=progress, leave=False
        ):
            td = env.reset()
            for _ in range(queries):
                td = env.step(actor(td))["next"]
            success = int(torch.as_tensor(td["success"]).reshape(-1)[0])
            successes += success
            if not success:
                for name, met in base.task_conditions().items():
                    meeting[name] = meeting.get(name, 0) + int(met[0])
    finally:
        env.close()
    return SuccessRate(task, suite, episodes, successes, meeting)
