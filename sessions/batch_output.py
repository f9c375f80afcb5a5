"""What a batch keeps: the KPI table of every run and the telemetry MCAP of a chosen few
(``bbw replay --telemetry all|worst:N|none``, the server's batches).

A batch of thousands of runs writes one :mod:`bbw.sessions.kpi_table` and, by default,
the telemetry of only its :data:`DEFAULT_WORST` worst runs (largest whole-run
``mse_bar2``) and of every run of a salvaged file. Which runs those are is known only at
the end, so the batch runs without telemetry and then runs the chosen ones again with it:
a replay is deterministic (it starts from rest with the same parameters), so the second
run is the first one's telemetry, at the cost of a few runs. A batch of no more runs than
it would keep writes every run's telemetry in one pass.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from bbw.sessions.batch import LapJob, LapOutcome, run_batch
from bbw.sessions.kpi_table import KpiTable, run_of_outcome

__all__ = ["DEFAULT_TELEMETRY", "DEFAULT_WORST", "TelemetryChoice", "run_batch_keeping"]

#: Runs that get a telemetry MCAP by default: the worst this many.
DEFAULT_WORST = 10
#: The ranking of "worst": the whole-run KPI, larger is worse.
RANK_KPI = "mse_bar2"


def _badness(outcome: LapOutcome) -> float:
    """The run's :data:`RANK_KPI`; -inf for a failed run or one without a finite value."""
    doc = outcome.result_json
    value = None if doc is None or not outcome.ok else doc["kpis"].get(RANK_KPI)
    if not isinstance(value, int | float) or not math.isfinite(value):
        return -math.inf
    return float(value)


def _salvaged(outcome: LapOutcome) -> bool:
    doc = outcome.result_json
    return doc is not None and doc.get("salvaged", False)


@dataclass(frozen=True)
class TelemetryChoice:
    """Which runs of a batch get their telemetry MCAP.

    Attributes
    ----------
    mode : {"all", "worst", "none"}
    worst : int
        With ``"worst"``: how many of the worst runs (by whole-run ``mse_bar2``); every
        run of a salvaged file is kept as well.
    """

    mode: Literal["all", "worst", "none"]
    worst: int = DEFAULT_WORST

    @classmethod
    def parse(cls, text: str) -> TelemetryChoice:
        """``"all"``, ``"none"``, ``"worst"`` (:data:`DEFAULT_WORST`), ``"worst:N"`` or
        ``"worst N"``; ``ValueError`` with a one-line reason otherwise."""
        head, _, count = text.strip().replace(" ", ":", 1).partition(":")
        count = count.strip()
        if head == "all" and not count:
            return cls("all")
        if head == "none" and not count:
            return cls("none")
        if head == "worst" and (not count or count.isdigit()):
            return cls("worst", int(count) if count else DEFAULT_WORST)
        raise ValueError(f"{text!r}: expected all, none, worst or worst:N (N >= 0)")

    def __str__(self) -> str:
        return f"worst:{self.worst}" if self.mode == "worst" else self.mode

    def picks(self, outcomes: Sequence[LapOutcome]) -> list[int]:
        """The indices (ascending) of the runs that get their telemetry."""
        ok = [k for k, o in enumerate(outcomes) if o.ok]
        if self.mode == "all":
            return ok
        if self.mode == "none":
            return []
        ranked = sorted(ok, key=lambda k: -_badness(outcomes[k]))[:self.worst]
        salvaged = [k for k in ok if _salvaged(outcomes[k])]
        return sorted(set(ranked) | set(salvaged))


#: What a batch keeps when nothing is said.
DEFAULT_TELEMETRY = TelemetryChoice("worst")


def run_batch_keeping(
    jobs: Sequence[LapJob], *, telemetry: TelemetryChoice = DEFAULT_TELEMETRY,
    table: str | Path | None = None, **batch: Any,
) -> list[LapOutcome]:
    """:func:`bbw.sessions.batch.run_batch` of ``jobs`` keeping the telemetry ``telemetry``
    chooses (of the jobs that name an ``out_path``) and writing the KPI table to ``table``.

    Parameters
    ----------
    jobs : sequence of LapJob
    telemetry : TelemetryChoice
    table : path, optional
        Where to write the KPI table (:class:`bbw.sessions.kpi_table.KpiTable`).
    **batch
        The other keywords of ``run_batch`` (``workers``, ``scheduler``, ``progress``...);
        ``progress`` sees the first pass only.

    Returns
    -------
    list of LapOutcome
        As ``run_batch`` gives them; ``out_path`` is set on the runs whose telemetry was
        written, None on the others. A chosen run whose telemetry cannot be written is
        failed with the reason, as ``run_batch`` fails it.

    Raises
    ------
    OSError
        If the table cannot be written (and as ``run_batch``).
    """
    if telemetry.mode == "all" or (telemetry.mode == "worst" and len(jobs) <= telemetry.worst):
        outcomes = run_batch(jobs, **batch)  # every run that succeeds keeps its telemetry
    else:
        outcomes = run_batch([dataclasses.replace(j, out_path=None) for j in jobs], **batch)
        chosen = [k for k in telemetry.picks(outcomes) if jobs[k].out_path is not None]
        if chosen:
            again = run_batch([jobs[k] for k in chosen],
                              **{**batch, "progress": None, "chunk_size": 1})
            for k, outcome in zip(chosen, again, strict=True):
                outcomes[k] = (dataclasses.replace(outcomes[k], out_path=outcome.out_path)
                               if outcome.ok else outcome)
    if table is not None:
        kpis = KpiTable()
        for k, outcome in enumerate(outcomes):
            kpis.add(run_of_outcome(k, outcome))
        kpis.write(table)
    return outcomes
