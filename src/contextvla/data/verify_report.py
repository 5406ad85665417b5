"""What ``contextvla dataset verify`` finds (``verify.py`` runs the checks): each ``Problem`` with where
it is (file, episodes, frame, key), and the ``Report`` of a run (errors decide the exit code, the
episodes they name are what ``dataset.skip_bad_episodes=true`` drops)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class Problem:
    """One finding. ``episodes``: the episodes it makes unusable (None: the whole dataset; [] none)."""

    level: str  # "error" | "warning"
    message: str
    file: str | None = None  # relative to the dataset root
    episodes: list[int] | None = None
    frame: int | None = None  # frame_index within the episode (with a single episode)
    key: str | None = None

    def line(self) -> str:
        where = [self.file] if self.file else []
        if self.episodes is not None and self.episodes:
            where.append(f"episode {self.episodes[0]}" if len(self.episodes) == 1
                         else f"episodes {format_ranges(self.episodes)}")
        if self.frame is not None:
            where.append(f"frame {self.frame}")
        if self.key:
            where.append(f"key {self.key!r}")
        return f"{self.level}: {', '.join(where) or 'dataset'}: {self.message}"


@dataclass
class Report:
    root: str
    level: str  # "cheap" | "deep"
    episodes: int = 0
    frames: int = 0
    files_checked: int = 0
    seconds: float = 0.0
    problems: list[Problem] = field(default_factory=list)

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.level == "error"]

    @property
    def warnings(self) -> list[Problem]:
        return [p for p in self.problems if p.level == "warning"]

    @property
    def ok(self) -> bool:
        return not self.errors

    def bad_episodes(self) -> list[int]:
        """Episodes named by an error (what skipping bad episodes drops)."""
        return sorted({e for p in self.errors for e in (p.episodes or [])})

    def fatal(self) -> list[Problem]:
        """Errors that concern the whole dataset (skipping episodes cannot avoid them)."""
        return [p for p in self.errors if p.episodes is None]

    def summary(self) -> str:
        return (f"{self.level} check of {self.root}: {self.episodes} episodes, {self.frames} frames, "
                f"{self.files_checked} files: {len(self.errors)} error(s), {len(self.warnings)} warning(s)")

    def format(self, limit: int | None = 50) -> str:
        lines = [self.summary()]
        shown = self.errors + self.warnings
        for p in shown[:limit] if limit is not None else shown:
            lines.append("  " + p.line())
        if limit is not None and len(shown) > limit:
            lines.append(f"  ... and {len(shown) - limit} more (contextvla dataset verify {self.root} --json OUT "
                         "lists them all)")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(ok=self.ok, errors=len(self.errors), warnings=len(self.warnings), bad_episodes=self.bad_episodes())
        return d


def format_ranges(values: Iterable[int], limit: int = 8) -> str:
    """``[1, 2, 3, 7]`` -> ``"1-3, 7"`` (at most ``limit`` runs, then how many values in all)."""
    v = sorted(set(int(x) for x in values))
    out, i = [], 0
    while i < len(v):
        j = i
        while j + 1 < len(v) and v[j + 1] == v[j] + 1:
            j += 1
        out.append(str(v[i]) if i == j else f"{v[i]}-{v[j]}")
        i = j + 1
    if len(out) > limit:
        return ", ".join(out[:limit]) + f", ... ({len(v)} in all)"
    return ", ".join(out)
