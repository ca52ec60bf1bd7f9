"""Stage ``demos``: :func:`_demos_stage` (motion-planned demonstrations, or an existing
dataset under ``demo_root``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vlafail_rl.envs.obs_modes import has_images
from vlafail_rl.pipeline.cache import StageCache, file_digest
from vlafail_rl.pipeline.config import PipelineConfig
from vlafail_rl.pipeline.stages.results import Demos

__all__ = ["_demos_stage"]


def _demos_stage(cfg: PipelineConfig, task: str, cache: StageCache) -> Demos:
    """Cached: the task's demonstrations, generated (``demos.num``) or external."""
    from vlafail_rl.data.demos import DemoConfig, generate_demos

    if cfg.demo_root is not None:
        return _external_demos(cfg, task, cache)

    def make(d: Path) -> dict[str, Any]:
        out = generate_demos(
            DemoConfig(
                task=task,
                num=cfg.demos.num,
                out_dir=d / "dataset",
                workers=cfg.demos.workers,
                obs_mode=cfg.obs_mode,
                image_size=cfg.image_size,
            )
        )
        return {"path": str(out), "dataset": file_digest(out / "dataset.json")}

    inputs = {"task": task, "num": cfg.demos.num, **_image_inputs(cfg, task)}
    return Demos.from_record(cache.run("demos", inputs, make))


def _image_inputs(cfg: PipelineConfig, task: str) -> dict[str, Any]:
    """Image demos also record the object's position (a training target of the image
    encoder), seen through the task's camera; state demos add nothing to the key."""
    from vlafail_rl.envs.registry import image_camera

    if not has_images(cfg.obs_mode):
        return {}
    return {
        "obs_mode": cfg.obs_mode,
        "image_size": cfg.image_size,
        "object_pos": True,
        "camera": image_camera(task),
    }


def _external_demos(cfg: PipelineConfig, task: str, cache: StageCache) -> Demos:
    """``<demo_root>/<task>``, checked against the run's observations and demo count."""
    from vlafail_rl.data.demos import load_dataset

    path = Path(cfg.demo_root) / task  # type: ignore[arg-type]
    _, doc = load_dataset(path)
    have = doc.get("obs_mode", "state")
    images = has_images(have)
    if have != cfg.obs_mode or (images and doc.get("image_size") != cfg.image_size):
        size = f" at {doc.get('image_size')}x{doc.get('image_size')}" if images else ""
        want = f" at {cfg.image_size}x{cfg.image_size}" if has_images(cfg.obs_mode) else ""
        raise ValueError(
            f"{path} holds {have!r} demos{size}, but the run has obs_mode={cfg.obs_mode!r}{want}"
        )
    if doc["num_episodes"] < cfg.demos.num:
        raise ValueError(
            f"{path} holds {doc['num_episodes']} demos, fewer than demos={cfg.demos.num}"
        )
    inputs = {"external": str(path), "dataset": file_digest(path / "dataset.json")}
    # the dataset where it is now (its digest is in the key), absolute
    here = {"path": str(path.resolve())}
    return Demos.from_record({**cache.run("demos", inputs, lambda d: {**here, **inputs}), **here})
