"""How far dead reckoning runs open-loop before it meets the 15 m threshold: the re-anchoring lag.

For each (anchor_lag_s, align_window_s) it replays the real drives (of the
folder given, else $CANSPOOFD_REAL_DATA, when either is) and the bundled
fixtures with the paper's detector, and prints the mean/max distance on
clean fixes and the false alarms. This is the measurement behind the
3 s / 6 s defaults in profile.Reconstruction.
Run: .venv/bin/python bench/lag_sweep.py [../shared/data]
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

from canspoofd import data
from canspoofd.core.engine import METHODS
from canspoofd.evaluation.real_drives import real_cases, real_data_dir
from canspoofd.evaluation.scoring import evaluate_case, fixture_cases

SETTINGS = [(2.0, 4.0), (3.0, 6.0), (4.0, 6.0), (6.0, 10.0), (8.0, 10.0)]


def main() -> int:
    out = Path("out/lag_sweep")
    real_data = real_data_dir(Path(sys.argv[1]) if len(sys.argv) > 1 else None)
    cases = [c for c in real_cases(real_data, out) if c.attack == "none"]
    cases += fixture_cases(data.fixtures_dir())
    print(
        "| lag s | window s | drive | method | mean m | max m | false alarms | detection delay s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for lag, window in SETTINGS:
        for case in cases:
            rec = replace(case.profile.reconstruction, anchor_lag_s=lag, align_window_s=window)
            tuned = replace(case, profile=replace(case.profile, reconstruction=rec))
            for method in METHODS:
                r, _, _ = evaluate_case(tuned, method)
                delay = (
                    "—"
                    if r.detected is None
                    else (f"{r.detection_delay_s:.1f}" if r.detected else "missed")
                )
                print(
                    f"| {lag:g} | {window:g} | {case.name} | {method} | {r.mean_error_m:.2f} | "
                    f"{r.max_error_m:.1f} | {r.false_alarms} | {delay} |"
                )
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
