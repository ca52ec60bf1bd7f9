"""The per-task stages of the pipeline, each cached by :class:`StageCache`, one module each.

demos -> train -> llmd (one fit per ``a0*`` seed, plus the global ablation) -> calibration
rollouts -> thresholds -> test rollouts per suite (collected live with LLMD, ACC and FAIL)
-> scores per seed (LLMD under each ``a0*`` and the baselines, replayed on the stored
rollouts; ACC ablations) -> evaluate.

========================================  ===============================================
stage                                     function
========================================  ===============================================
``demos``                                 :func:`.demos._demos_stage`
``train``                                 :func:`.train._train_stage`
``llmd-seed<k>``, ``llmd-global``         :func:`.llmd._llmd_stage`
``acc-vmin``                              :func:`.acc._vmin_stage`
``rollouts-calibration``, ``-test-<s>``   :func:`.collect._collect_stage`
``thresholds``                            :func:`.thresholds._thresholds_stage`
``scores-seed<k>``                        :func:`.scores._scores_stage`
``ablation-R<r>``                         :func:`.task._executed_ablation`
(all of a task, in order)                 :func:`.task.run_task`
========================================  ===============================================

Each stage returns a typed result (:mod:`.results`: ``Demos``, ``Trained``, ``LLMDFits``,
``AccVmin``, ``Collection``, ``Thresholds``, ``Scores``) wrapping the record its stage cached;
every seed the stages derive comes from :class:`vlafail_rl._seeds.PipelineSeeds`.

Seed ``s`` of the seed-dependent stages uses ``a0*`` drawn from ``noise_seed + s`` (seed 0 is
the checkpoint's own ``a0*``, the one the policy sampled from during collection, so its LLMD
scores are the live ones) and baseline sampling seeded by ``s``. ACC has no randomness: it is
identical across seeds.
"""

from __future__ import annotations

from vlafail_rl._seeds import PipelineSeeds
from vlafail_rl.pipeline.stages.acc import _acc_variants, _vmin_stage, acc_grid
from vlafail_rl.pipeline.stages.collect import _collect_stage, _Rollouts
from vlafail_rl.pipeline.stages.demos import _demos_stage
from vlafail_rl.pipeline.stages.llmd import _llmd_stage
from vlafail_rl.pipeline.stages.results import (
    AccVmin,
    Collection,
    Demos,
    LLMDFit,
    LLMDFits,
    Scores,
    Thresholds,
    Trained,
)
from vlafail_rl.pipeline.stages.scores import _scores_stage
from vlafail_rl.pipeline.stages.task import _executed_ablation, run_task
from vlafail_rl.pipeline.stages.thresholds import _thresholds_stage
from vlafail_rl.pipeline.stages.train import _train_stage

__all__ = [
    "AccVmin",
    "Collection",
    "Demos",
    "LLMDFit",
    "LLMDFits",
    "PipelineSeeds",
    "Scores",
    "Thresholds",
    "Trained",
    "_Rollouts",
    "_acc_variants",
    "_collect_stage",
    "_demos_stage",
    "_executed_ablation",
    "_llmd_stage",
    "_scores_stage",
    "_thresholds_stage",
    "_train_stage",
    "_vmin_stage",
    "acc_grid",
    "run_task",
]
