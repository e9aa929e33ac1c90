"""What a reader saw: per-class counts of kept, clipped, ignored, dropped and rejected objects.

Readers never drop anything silently; every object of every label file ends up in exactly one of
`kept`, `dontcare`, `ignored`, `dropped` or `rejected` (or its frame is counted in
`rejected_frames`). `clipped` counts, in addition, the boxes that reached outside their image.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

from distinajax.data.records import DataFormatError

Problem = tuple[str, int, str, str]  # (path, 1-based line or 0, field, message)

HISTOGRAM_BIN_M = 10.0
_BAR_WIDTH = 40


@dataclasses.dataclass
class ReadSummary:
    """Counts for one read (or several, via `merge`).

    kept:     objects that became positives, by *target* class name.
    clipped:  boxes (kept or ignore regions) clipped to the image, by source class name.
    dontcare: DontCare lines turned into ignore regions.
    ignored:  objects of classes mapped to "ignore" (also ignore regions), by source name.
    dropped:  objects of classes mapped to "drop", by source name.
    rejected: bad objects skipped in collect mode, by source name ("?" when unreadable).
    distances: the kept objects' distance targets, metres, for the histogram.
    """

    classes: tuple[str, ...] = ()  # configured classes, to list zero counts in order
    frames: int = 0
    frames_without_objects: int = 0
    rejected_frames: int = 0
    # Rejected objects whose box was still readable: kept as ignore regions, so a visible
    # object with a bad distance is never trained as background.
    rejected_as_ignore: int = 0
    unlabelled_images: int = 0
    # Frames kept without calibration because their calib file was unusable (the problem
    # is in `problems`): only the pinhole comparison of evaluation loses them.
    calib_problems: int = 0
    kept: Counter[str] = dataclasses.field(default_factory=Counter)
    clipped: Counter[str] = dataclasses.field(default_factory=Counter)
    dontcare: int = 0
    ignored: Counter[str] = dataclasses.field(default_factory=Counter)
    dropped: Counter[str] = dataclasses.field(default_factory=Counter)
    rejected: Counter[str] = dataclasses.field(default_factory=Counter)
    problems: list[Problem] = dataclasses.field(default_factory=list)
    distances: list[float] = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when nothing was rejected (clipping, ignoring and dropping are not errors)."""
        return not self.problems and not self.rejected_frames and not sum(self.rejected.values())

    @property
    def objects(self) -> int:
        """Number of kept objects (positives) over all classes."""
        return sum(self.kept.values())

    def add_problem(self, error: DataFormatError) -> None:
        self.problems.append((error.path, error.line, error.field, error.message))

    def merge(self, other: ReadSummary) -> ReadSummary:
        """Adds `other`'s counts into this summary in place; returns self for chaining."""
        self.classes = self.classes or other.classes
        self.frames += other.frames
        self.frames_without_objects += other.frames_without_objects
        self.rejected_frames += other.rejected_frames
        self.rejected_as_ignore += other.rejected_as_ignore
        self.unlabelled_images += other.unlabelled_images
        self.calib_problems += other.calib_problems
        self.dontcare += other.dontcare
        for name in ("kept", "clipped", "ignored", "dropped", "rejected"):
            getattr(self, name).update(getattr(other, name))
        self.problems.extend(other.problems)
        self.distances.extend(other.distances)
        return self

    def histogram(self, bin_m: float = HISTOGRAM_BIN_M) -> list[tuple[float, float, int]]:
        """Kept distances in bins of `bin_m` metres from 0: [(low, high, count)], none if empty."""
        if not self.distances:
            return []
        counts: Counter[int] = Counter(int(math.floor(d / bin_m)) for d in self.distances)
        top = max(counts)
        return [(i * bin_m, (i + 1) * bin_m, counts.get(i, 0)) for i in range(top + 1)]

    def format(self, max_problems: int = 50) -> str:
        """A readable multi-line report: frames, per-class counts, distance histogram, problems."""
        lines = [
            f"frames: {self.frames} read, {self.frames_without_objects} without objects, "
            f"{self.rejected_frames} rejected"
        ]
        if self.unlabelled_images:
            lines.append(f"images without a label file (not read): {self.unlabelled_images}")
        if self.calib_problems:
            lines.append(f"unusable calib files (frames kept, without the pinhole comparison): "
                         f"{self.calib_problems}")
        lines.append(
            f"objects: {self.objects} kept, {sum(self.clipped.values())} clipped, "
            f"{self.dontcare} DontCare, {sum(self.ignored.values())} ignored, "
            f"{sum(self.dropped.values())} dropped, {sum(self.rejected.values())} rejected"
            f" ({self.rejected_as_ignore} of them kept as ignore regions)"
        )
        lines.extend(_table("kept per class", self.kept, self.classes))
        lines.extend(_table("clipped per class", self.clipped))
        lines.extend(_table("ignored per class (mapped to ignore)", self.ignored))
        lines.extend(_table("dropped per class", self.dropped))
        lines.extend(_table("rejected per class", self.rejected))
        hist = self.histogram()
        if hist:
            lo, hi = min(self.distances), max(self.distances)
            lines.append(f"distance histogram ({HISTOGRAM_BIN_M:g} m bins, {lo:.2f}-{hi:.2f} m):")
            peak = max(c for _, _, c in hist)
            for low, high, count in hist:
                bar = "#" * (round(_BAR_WIDTH * count / peak) if count else 0)
                span = f"{low:g}-{high:g} m"
                lines.append(f"  {span:>11} {count:7d} {bar}".rstrip())
        if self.problems:
            lines.append(f"problems: {len(self.problems)}")
            for path, line, field, message in self.problems[:max_problems]:
                where = f"{path}:{line}" if line else path
                lines.append(f"  {where}: field {field!r}: {message}")
            if len(self.problems) > max_problems:
                lines.append(f"  ... and {len(self.problems) - max_problems} more")
        if not self.ok:
            lines.append("status: ERRORS")
        else:  # nothing read is not a clean dataset: `data check` fails on it too
            lines.append("status: OK" if self.frames else "status: EMPTY (no frames read)")
        return "\n".join(lines)


def _table(title: str, counts: Counter[str], order: tuple[str, ...] = ()) -> list[str]:
    """Rows `name count`: the names of `order` first (zeros included), then any others sorted."""
    names = list(order) + sorted(k for k in counts if k not in order)
    if not names:
        return []
    width = max(len(k) for k in names)
    return [f"{title}:"] + [f"  {name:<{width}} {counts.get(name, 0):7d}" for name in names]
