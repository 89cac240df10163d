"""The paper's Table 1 for our agents: scores of kinematic beats, their mean and standard error
over songs and seeds, the rows (`TableRow`), the paper's own numbers and the markdown layout."""

from __future__ import annotations

import dataclasses
import html
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from clients.rl.envs import resolve_env_id
from dance.data.store import Store, StoreError
from dance.metrics import kinematic_beats, motion_music_scores
from dance.music import FPS, MusicFeatures

SCORE_KEYS = ("f1_16", "f1_32", "f1_64", "align")
KINDS = ("beat", "peak")
METHOD_LABELS = {"rm": "Proposed w/ RM", "no-rm": "Proposed w/o RM", "bpm": "BPM-based control", "random": "Random policy"}

PAPER_TABLE = {
    "aist": ("AIST++ dancers", {"beat": (0.269, 0.164, 0.087, 0.259), "peak": (0.290, 0.173, 0.087, 0.588)}),
    "ur5": {
        "bpm": {"beat": (0.612, 0.353, 0.175, 0.247), "peak": (0.766, 0.463, 0.233, 0.545)},
        "no-rm": {"beat": (0.586, 0.311, 0.142, 0.210), "peak": (0.807, 0.499, 0.247, 0.539)},
        "rm": {"beat": (0.571, 0.304, 0.152, 0.208), "peak": (0.806, 0.499, 0.248, 0.542)},
    },
    "cartpole": {
        "no-rm": {"beat": (0.400, 0.181, 0.073, 0.184), "peak": (0.505, 0.271, 0.122, 0.517)},
        "rm": {"beat": (0.395, 0.209, 0.100, 0.206), "peak": (0.503, 0.290, 0.137, 0.536)},
    },
}
"""The paper's Table 1 (F1@1/16, F1@1/32, F1@1/64, AlignScore), reported next to ours."""


Scores = dict[str, dict[str, dict[str, float | None]]]
"""Mean and standard error per kind (beat, peak) and score key: ``{"beat": {"f1_16": {"mean", "se"}, ...}, ...}``."""


@dataclass
class TableRow:
    """One line pair (Beat, Peak) of the table. ``scores`` is None when ``status`` is not ok.
    Rows of a method (``method`` set) also carry what its dances averaged: the reward model's
    similarity, the L1 distance to the human flow and the penalised fraction of steps."""

    group: str
    label: str
    status: str
    note: str
    n: int | None
    scores: Scores | None
    method: str | None = None
    similarity_mean: float | None = None
    l1_to_human_mean: float | None = None
    penalised_fraction: float | None = None

    def to_json(self) -> dict[str, Any]:
        """The row as table.json holds it (a method's keys only on a method's rows, the penalised
        fraction only where the dances counted penalties)."""
        out: dict[str, Any] = {"group": self.group, "label": self.label, "status": self.status, "note": self.note, "n": self.n, "scores": self.scores}
        if self.method is not None:
            out.update(method=self.method, similarity_mean=self.similarity_mean, l1_to_human_mean=self.l1_to_human_mean)
            if self.penalised_fraction is not None:
                out["penalised_fraction"] = self.penalised_fraction
        return out


def score_record(beats: np.ndarray, music: MusicFeatures, frames: int) -> dict[str, dict[str, float]]:
    """Table 1 scores of kinematic beats ``(B,)`` against ``music`` cut to the ``frames`` both last."""
    frames = min(frames, len(music.features))
    beats = np.asarray(beats)
    cut = dataclasses.replace(music, features=music.features[:frames], beats=music.beats[music.beats < frames], peaks=music.peaks[music.peaks < frames])
    return motion_music_scores(beats[beats < frames], cut)


def summarise(scores: Sequence[dict[str, dict[str, float]]]) -> Scores:
    """Mean and standard error (``std(ddof=1) / sqrt(n)``, None for one sample) of each score over runs."""
    summary: Scores = {}
    for kind in KINDS:
        summary[kind] = {}
        for key in SCORE_KEYS:
            values = np.array([s[kind][key] for s in scores], dtype=np.float64)
            se = float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else None
            summary[kind][key] = {"mean": float(values.mean()), "se": se}
    return summary


def dataset_rows(data: str, max_seconds: float) -> list[TableRow]:
    """The store's own test dancers (kinematic beats of their joints) and their other-song control."""
    try:
        store = Store(data)
    except StoreError as exc:
        note = f"no store: {exc}"
        return [row("reference", "Dataset dancers (joints)", [], "n/a", note), row("control", "Dataset dancers vs other song", [], "n/a", note)]
    videos = [v for v in store.videos("test") if v.get("joints")]
    music_ids = sorted({v["music_id"] for v in videos})
    music = {m: store.music(m) for m in music_ids}
    own, controls = [], []
    for v in videos:
        joints = store.joints(v["video_id"])
        frames = min(int(round(max_seconds * FPS)), len(joints))
        beats = kinematic_beats(joints[:frames])
        own.append(score_record(beats, music[v["music_id"]], frames))
        if len(music_ids) > 1:
            other = music_ids[(music_ids.index(v["music_id"]) + 1) % len(music_ids)]
            controls.append(score_record(beats, music[other], frames))
    note = "" if videos else "the store's test split has no videos with joints"
    return [
        row("reference", "Dataset dancers (joints)", own, "ok" if own else "n/a", note),
        row("control", "Dataset dancers vs other song", controls, "ok" if controls else "n/a", note or ("" if controls else "needs two songs or more")),
    ]


def paper_rows(agent: str) -> list[TableRow]:
    """The paper's Table 1 rows for this agent and its AIST++ row (`PAPER_TABLE`)."""
    name, scores = PAPER_TABLE["aist"]
    rows = [_paper_row(f"paper: {name}", scores)]
    key = "cartpole" if resolve_env_id(agent) == resolve_env_id("cartpole") else "ur5" if resolve_env_id(agent) == resolve_env_id("ur5") else None
    for method, values in PAPER_TABLE.get(key, {}).items():
        rows.append(_paper_row(f"paper: {METHOD_LABELS[method]}", values))
    return rows


def _paper_row(label: str, values: dict[str, tuple[float, ...]]) -> TableRow:
    scores = {kind: {key: {"mean": v, "se": None} for key, v in zip(SCORE_KEYS, values[kind], strict=True)} for kind in KINDS}
    return TableRow("paper", label, "ok", "paper Table 1", None, scores)


def row(group: str, label: str, scores: Sequence[dict[str, dict[str, float]]], status: str, note: str) -> TableRow:
    """A table row: mean ± SE over ``scores`` (one per song and seed), or none when ``status`` is not ok."""
    return TableRow(group, label, status, note, len(scores), summarise(scores) if scores and status == "ok" else None)


def markdown_table(rows: Sequence[TableRow], title: str) -> str:
    """Table 1's layout: a Beat and a Peak line per row, ``mean ± SE`` (n = songs x seeds)."""
    lines = [f"## {title}", "", "| Method | | F1@1/16 | F1@1/32 | F1@1/64 | AlignScore | n | note |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for kind in KINDS:
            first = kind == KINDS[0]
            if r.scores is None:
                cells = [r.status] * len(SCORE_KEYS)
            else:
                cells = [_cell(r.scores[kind][key]) for key in SCORE_KEYS]
            label = f"**{r.label}**" if first else ""
            n = "" if not first or r.n is None else str(r.n)
            note = r.note if first else ""
            lines.append(f"| {label} | {kind.capitalize()} | " + " | ".join(cells) + f" | {n} | {note} |")
    return "\n".join(lines) + "\n"


def html_table(rows: Sequence[TableRow]) -> str:
    """`markdown_table`'s rows as an HTML ``<table>``: one ``<tbody>`` per row, its Beat and Peak
    lines, the method, n and note spanning both; text escaped, no styles of its own."""
    head = "".join(f"<th>{name}</th>" for name in ("Method", "", "F1@1/16", "F1@1/32", "F1@1/64", "AlignScore", "n", "note"))
    parts = [f"<table>\n<thead><tr>{head}</tr></thead>"]
    for r in rows:
        lines = []
        for kind in KINDS:
            cells = [r.status] * len(SCORE_KEYS) if r.scores is None else [_cell(r.scores[kind][key]) for key in SCORE_KEYS]
            line = "".join(f"<td>{html.escape(c)}</td>" for c in [kind.capitalize(), *cells])
            if kind == KINDS[0]:
                span = f'rowspan="{len(KINDS)}"'
                n = "" if r.n is None else str(r.n)
                line = f"<th {span}>{html.escape(r.label)}</th>{line}<td {span}>{n}</td><td {span}>{html.escape(r.note)}</td>"
            lines.append(f"<tr>{line}</tr>")
        parts.append(f'<tbody class="{html.escape(r.group)}" data-status="{html.escape(r.status)}">{"".join(lines)}</tbody>')
    return "\n".join(parts) + "\n</table>\n"


def _cell(value: dict[str, float | None]) -> str:
    se = value["se"]
    return f"{value['mean']:.3f}" if se is None else f"{value['mean']:.3f} ± {se:.3f}"
