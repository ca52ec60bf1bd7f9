"""``vlafail suites``: the tasks and their ID and OOD suites."""

from __future__ import annotations

from dataclasses import dataclass

from vlafail_rl.envs.registry import SUITES, TASKS, get_task, list_suites


@dataclass
class Suites:
    """List the tasks (horizon, control mode) and their ID and OOD suites, image-only and
    language ones too."""

    task: str | None = None
    """Only this task."""

    def run(self) -> str:
        tasks = [get_task(self.task)] if self.task else list(TASKS.values())
        lines = []
        width = max(13, *(len(n) for n in SUITES))
        family_width = max(11, *(len(s.family) for s in SUITES.values()))
        for spec in tasks:
            lines.append(f"{spec.name} ({spec.episode_length}-step episodes, {spec.control_mode})")
            for name in list_suites(spec.name, obs_mode="rgb", language=True):
                s = SUITES[name]
                note = " (instruction policies only)" if s.language is not None else ""
                lines.append(f"  {name:<{width}} {s.family:<{family_width}} {s.description}{note}")
        return "\n".join(lines)


def main(cmd: Suites) -> None:
    print(cmd.run())
