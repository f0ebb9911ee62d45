"""Where the tests find the measured data they compare against (see data/README.md)."""

from __future__ import annotations

from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent / "data"
PX4_RESPONSE_CSV = DATA_DIR / "px4_sih_v1.16_response.csv"

# PX4 v1.16 + SIH answering velocity-only setpoints (the reference) ...
PX4_VELOCITY_V2_CSV = DATA_DIR / "px4_sih_v1.16_velocity_v2.csv"
PX4_VELOCITY_V2_DIAG_CSV = DATA_DIR / "px4_sih_v1.16_velocity_v2.diag.csv"
# ... and velocity with acceleration feed-forward cancelling SIH's drag.
PX4_VELOCITY_ACCFF_V2_CSV = DATA_DIR / "px4_sih_v1.16_velocity_accff_v2.csv"
PX4_VELOCITY_ACCFF_V2_DIAG_CSV = DATA_DIR / "px4_sih_v1.16_velocity_accff_v2.diag.csv"

# Braking by position setpoint, Hold and zero velocity: three runs, (main, diag) each.
PX4_POSITION_BRAKE_RUNS = tuple(
    (
        DATA_DIR / f"px4_sih_v1.16_position_brake{suffix}.csv.gz",
        DATA_DIR / f"px4_sih_v1.16_position_brake{suffix}.diag.csv.gz",
    )
    for suffix in ("", "_rep2", "_rep3")
)
PX4_POSITION_BRAKE_SUMMARY = DATA_DIR / "px4_sih_v1.16_position_brake.summary.txt"
