"""Where an image (RGB) policy query's time goes, per query (R = 8 control steps, H = 16).

Measured side by side in one run (envs interleaved episode by episode, the small parts
interleaved call by call; best of repeats), PickCube, CPU Vulkan renderer:

1. env step of a zero chunk: ``obs_mode="state"`` (``render_backend="none"``) against
   ``obs_mode="rgb"`` (``render_backend="cpu"``, 128 x 128 camera): the cost of rendering.
   Every episode is 12 queries from ``reset_with_seed(round)``, so all envs see the same
   scenes; resets are timed apart from the steps.
2. the rgb env rendering at the policy's resolution, ``task_kwargs={"sensor_configs":
   {"width": 64, "height": 64}}`` (passed through ``ManiSkillEnv`` to ``gym.make``; the
   pixels are checked to come out 64 x 64), against 128. Rendering at 64 gives other pixels
   than the project's ``resize_pixels`` (area) of the 128 image, which the demos are
   recorded with: the mean absolute difference over every query's image is printed. It is
   only a valid speed-up where demos are recorded the same way.
3. rendering once per query (the wrapper's default: the R - 1 inner control steps skip
   ManiSkill's observation, only the query's last step renders) against rendering after
   every control step (``observe_every_step=True``, what ``env.step`` does); images and
   end-effector positions are checked to be identical.
4. ``resize_pixels`` 128 -> 64 of one image.
5. one query of ``PolicyActor(noise="fixed")`` (chunk and LLMD features, K = 10 Euler
   steps) of a default ``FlowPolicy`` (width 128, depth 3) with a 64 x 64 image
   encoder against the same policy on state observations (``image_size=0``). The weights
   are random: the query's time does not depend on their values.
6. the detectors per query: ``LLMDStatistics.score`` (fitted on random features) and one
   ``acc_step``.

torch runs with 1 thread (as in ``bench_env``). The renderer runs its own threads.

Run: ``.venv/bin/python -m benchmarks.bench_rgb`` (about 1.5 minutes on the loaded machine,
20 s of it env start-up).

Measured on 2 CPU cores shared with other engineers' jobs, torch 2.13.0+cpu,
ManiSkill 3.0.1, SAPIEN 3.0.3. Command: ``.venv/bin/python -m benchmarks.bench_rgb``.

Run of 2026-12-14 23:27 UTC, load (1-minute ``uptime``) 5.0 to 5.3 (a training job shared the
cores, so every absolute time is an upper bound, the state step three times its idle value;
read the ratios). Per query (R = 8, H = 16), PickCube, the wrapper rendering once per query:

=============================================  ===========  =====================
part                                           ms / query   share of an rgb query
=============================================  ===========  =====================
env step, rgb 128 (render + physics)           338          87.6%
resize 128 -> 64 (``resize_pixels``)           0.32         0.1%
policy query, image policy 64 (+ features)     47           12.2%
detectors (LLMD score 0.19 + ACC step 0.12)    0.31         0.1%
total                                          386          100% (2.6 queries/s)
=============================================  ===========  =====================

- rendering once per query vs after every control step: 338 vs 1403 ms, **0.24x**, with
  identical images and end-effector positions (an earlier run of the prototype of this, at
  load 4-5, gave 0.21x-0.22x: 152 vs 732 ms).
- env step, rgb rendered at 64 instead of 128: 0.98x (earlier run 0.95x): the CPU
  renderer's cost barely depends on the pixel count. Render-at-64 vs
  ``resize_pixels(render-at-128)``, 36 images (3 seeds x 12 queries): mean absolute
  difference 9.25 of 255, 72.8% of values differ, 18.7% by more than 16, max 144 (same
  view and fov; the differences are the aliased table texture and edges).
- rgb / state step 1.8x (rendering once: about 150 ms of the query); image / state policy
  query 1.07x (earlier run, less load: 1.20x; the policy alone in a process without envs
  at load 4.0: 17.5 ms vs 15.2 ms).
- resets (once per 12-query episode): state 55 ms, rgb 352 ms.
- control steps/s: rgb 128 23.7 (10.9 when every step rendered, earlier run), state 43.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

from benchmarks._timing import interleaved
from vlafail_rl.detectors import ACCConfig, ACCState, LLMDStatistics, acc_step
from vlafail_rl.envs import ChunkConfig, ManiSkillEnv
from vlafail_rl.policies import FlowPolicy, FlowPolicyConfig, Normalizer, PolicyActor
from vlafail_rl.policies.module import resize_pixels

TASK = "PickCube"
H, R = 16, 8
SIZE = 64  # the policy's image side (the demos' default --image-size)
ROUNDS = 3  # timed episodes per env (after one warm-up query each)


def load() -> str:
    """The 1/5/15-minute load averages, as ``uptime`` prints them."""
    return "load " + ", ".join(f"{x:.2f}" for x in os.getloadavg())


def make_envs() -> dict[str, ManiSkillEnv]:
    chunk = ChunkConfig(H, R)
    envs = {
        "state": ManiSkillEnv(TASK, chunk=chunk, obs_mode="state", seed=0),
        "rgb 128": ManiSkillEnv(TASK, chunk=chunk, obs_mode="rgb", render_backend="cpu", seed=0),
        "rgb 128, every step": ManiSkillEnv(
            TASK, chunk=chunk, obs_mode="rgb", render_backend="cpu", seed=0, observe_every_step=True
        ),
        f"rgb {SIZE}": ManiSkillEnv(
            TASK,
            chunk=chunk,
            obs_mode="rgb",
            render_backend="cpu",
            seed=0,
            task_kwargs={"sensor_configs": {"width": SIZE, "height": SIZE}},
        ),
    }
    side = envs[f"rgb {SIZE}"].observation_spec["pixels"].shape[-2]
    if side != SIZE:
        raise RuntimeError(f"sensor_configs did not reach the camera: {side} x {side} pixels")
    return envs


def time_envs(
    envs: dict[str, ManiSkillEnv],
) -> tuple[dict[str, float], dict[str, float], dict[str, list[TensorDict]]]:
    """Best per-query step seconds and best reset seconds of each env (and the prototype),
    with every query's pixels and end-effector position for the comparisons."""
    queries = envs["state"].episode_length // R
    zero = torch.zeros(H, 4)
    step_best: dict[str, float] = {}
    reset_best: dict[str, float] = {}
    frames: dict[str, list[TensorDict]] = {}
    runs: dict[str, tuple[ManiSkillEnv, Callable[[TensorDict], TensorDict]]] = {
        name: (env, lambda td, env=env: env.step(td.set("action", zero))["next"])
        for name, env in envs.items()
    }
    for env, step in runs.values():  # warm-up: first renders and allocations
        step(env.reset_with_seed(10**6))
    for r in range(ROUNDS):
        for name, (env, step) in runs.items():
            start = time.perf_counter()
            td = env.reset_with_seed(r)
            reset = time.perf_counter() - start
            keep = frames.setdefault(name, [])
            start = time.perf_counter()
            for _ in range(queries):
                td = step(td)
                keep.append(td.select(*(k for k in ("pixels", "ee_pos") if k in td)).clone())
            steps = (time.perf_counter() - start) / queries
            step_best[name] = min(step_best.get(name, float("inf")), steps)
            reset_best[name] = min(reset_best.get(name, float("inf")), reset)
    return step_best, reset_best, frames


def time_small_parts(obs_rgb: int, obs_state: int, pix128: torch.Tensor) -> dict[str, float]:
    """Seconds per call of the resize, the two policy queries and the detectors."""
    torch.manual_seed(0)

    def actor(obs_dim: int, image_size: int) -> PolicyActor:
        cfg = FlowPolicyConfig(obs_dim=obs_dim, action_dim=4, image_size=image_size)
        norm = Normalizer.fit(torch.randn(256, obs_dim), torch.rand(256, 4))
        return PolicyActor(FlowPolicy(cfg, norm).eval(), noise="fixed")

    rgb_actor, state_actor = actor(obs_rgb, SIZE), actor(obs_state, 0)
    pix64 = resize_pixels(pix128, SIZE)
    td_rgb = TensorDict({"observation": torch.randn(obs_rgb), "pixels": pix64})
    td_state = TensorDict({"observation": torch.randn(obs_state)})
    width = rgb_actor.chunked.feature_dim
    stats = LLMDStatistics.fit([torch.randn(2048, H, width)])
    feats = rgb_actor(td_rgb.clone())["llmd_features"].unsqueeze(0)
    acc_cfg = ACCConfig(executed=R)
    acc_state = ACCState.zeros(batch_size=1, horizon=H, dim=4)
    chunk = torch.rand(1, H, 4)
    n = 20  # calls per timing of the sub-millisecond parts

    def many(fn: Callable[[], object]) -> Callable[[], None]:
        def run() -> None:
            for _ in range(n):
                fn()

        return run

    best = interleaved(
        {
            "resize": many(lambda: resize_pixels(pix128, SIZE)),
            "policy rgb": lambda: rgb_actor(td_rgb.clone()),
            "policy state": lambda: state_actor(td_state.clone()),
            "llmd score": many(lambda: stats.score(feats)),
            "acc step": many(lambda: acc_step(acc_state, chunk, acc_cfg)),
        },
        rounds=15,
    )
    for name in ("resize", "llmd score", "acc step"):
        best[name] /= n
    return best


def main() -> None:
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread; {load()}")
    start = time.perf_counter()
    envs = make_envs()
    print(f"env start-up {time.perf_counter() - start:.0f} s; {load()}")
    step, reset, frames = time_envs(envs)
    obs_rgb = envs["rgb 128"].observation_spec["observation"].shape[-1]
    obs_state = envs["state"].observation_spec["observation"].shape[-1]
    for env in envs.values():
        env.close()
    print(f"env timing done; {load()}")

    big = torch.stack([f["pixels"] for f in frames["rgb 128"]])
    small = torch.stack([f["pixels"] for f in frames[f"rgb {SIZE}"]])
    diff = (small.int() - resize_pixels(big, SIZE).int()).abs()
    every = frames["rgb 128, every step"]
    same = all(
        torch.equal(a["pixels"], b["pixels"]) and torch.equal(a["ee_pos"], b["ee_pos"])
        for a, b in zip(frames["rgb 128"], every, strict=True)
    )

    small_parts = time_small_parts(obs_rgb, obs_state, big[0])
    print(f"small parts done; {load()}")
    det = small_parts["llmd score"] + small_parts["acc step"]
    parts = {
        "env step, rgb 128 (render + physics)": step["rgb 128"],
        f"resize 128 -> {SIZE} (resize_pixels)": small_parts["resize"],
        f"policy query, image policy {SIZE} (+ features)": small_parts["policy rgb"],
        "detectors (LLMD score + ACC step)": det,
    }
    total = sum(parts.values())
    print(f"\nper query (R = {R}, H = {H}), {TASK}; share of an rgb query ({total * 1e3:.0f} ms):")
    for name, sec in parts.items():
        print(f"  {name:<46} {sec * 1e3:9.2f} ms  {sec / total:6.1%}")
    print(f"  {'total':<46} {total * 1e3:9.2f} ms  ({1 / total:.2f} queries/s)")
    print("alternatives (not in the total):")
    others = {
        "env step, state (no rendering)": step["state"],
        f"env step, rgb rendered at {SIZE}": step[f"rgb {SIZE}"],
        "env step, rgb 128 rendered every control step": step["rgb 128, every step"],
        "policy query, state policy (+ features)": small_parts["policy state"],
        "detectors: LLMD score": small_parts["llmd score"],
        "detectors: ACC step": small_parts["acc step"],
    }
    for name, sec in others.items():
        print(f"  {name:<46} {sec * 1e3:9.2f} ms")
    print("resets (per episode of 12 queries, not in the total):")
    for name, sec in reset.items():
        print(f"  {name:<46} {sec * 1e3:9.1f} ms")
    ratios = {
        "rgb 128 / state step": f"{step['rgb 128'] / step['state']:.1f}x",
        "rendering per query (rgb 128 - state)": f"{(step['rgb 128'] - step['state']) * 1e3:.0f}ms",
        f"rgb {SIZE} / rgb 128 step": f"{step[f'rgb {SIZE}'] / step['rgb 128']:.2f}x",
        "render once / every step (rgb 128)": (
            f"{step['rgb 128'] / step['rgb 128, every step']:.2f}x "
            f"(images and ee positions identical: {same})"
        ),
        "image / state policy query": (
            f"{small_parts['policy rgb'] / small_parts['policy state']:.2f}x"
        ),
    }
    print("ratios:")
    for name, text in ratios.items():
        print(f"  {name:<46} {text}")
    print(
        f"render at {SIZE} vs resize_pixels(render at 128), {len(big)} images: mean |diff| "
        f"{diff.float().mean():.2f} of 255, {(diff > 0).float().mean():.1%} of values differ, "
        f"{(diff > 16).float().mean():.1%} by more than 16, max {int(diff.max())}"
    )
    rates = f"rgb 128 {R / step['rgb 128']:.1f}, state {R / step['state']:.0f}"
    print(f"control steps/s: {rates}")
    print(f"done; {load()}")


if __name__ == "__main__":
    main()
