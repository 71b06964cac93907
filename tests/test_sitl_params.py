"""The PX4 parameters file the SITL benchmarks boot PX4 SIH with (vehicles/px4-sih.params).

The flights themselves need SITL (docs/sitl.md); what CI can check is that the shipped file
reads, and that a broken line is refused with the file, line and problem named.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from sitl_flight import PX4_PARAMS, px4_params_arg, read_px4_params

#: PX4's documented range of each gain the file sets (mc_pos_control
#: multicopter_position_control_gain_params.c of the kit's snapshot, @min / @max): PX4 does not
#: enforce them on a parameter set, so this file must.
PX4_RANGES = {"MPC_XY_P": (0.0, 2.0), "MPC_XY_VEL_P_ACC": (1.2, 5.0),
              "MPC_XY_VEL_I_ACC": (0.0, 60.0), "MPC_Z_P": (0.0, 1.5),
              "MPC_Z_VEL_P_ACC": (2.0, 15.0)}


def test_shipped_file_tunes_ekf2_to_sih_and_stiffens_the_position_loop() -> None:
    params = read_px4_params(PX4_PARAMS)
    assert params == {"EKF2_ACC_NOISE": "1.0", "EKF2_GYR_NOISE": "0.09",
                      "MPC_XY_P": "2.0", "MPC_XY_VEL_P_ACC": "5.0", "MPC_XY_VEL_I_ACC": "5.0",
                      "MPC_Z_P": "1.5", "MPC_Z_VEL_P_ACC": "8.0"}
    # EKF2 clamps both noises to [0, 1] (ekf.cpp updateParameters): a larger value would
    # silently mean 1.
    assert all(0.0 < float(params[k]) <= 1.0 for k in ("EKF2_ACC_NOISE", "EKF2_GYR_NOISE"))
    for name, value in params.items():
        if name.startswith("MPC_"):
            lo, hi = PX4_RANGES[name]
            assert lo <= float(value) <= hi, f"{name} {value} outside PX4's range {lo}-{hi}"


def test_comments_blank_lines_and_case(tmp_path: Path) -> None:
    f = tmp_path / "p.params"
    f.write_text("# header\n\nekf2_gps_delay 0   # SIH's GPS has no delay\nMPC_XY_P\t1.5\n")
    assert read_px4_params(f) == {"EKF2_GPS_DELAY": "0", "MPC_XY_P": "1.5"}


@pytest.mark.parametrize(("line", "problem"), [
    ("MPC_XY_P", "expected 'NAME VALUE'"),
    ("MPC_XY_P 1 2", "expected 'NAME VALUE'"),
    ("MPC-XY-P 1", "expected 'NAME VALUE'"),
    ("MPC_XY_P fast", "MPC_XY_P: value is not a number (got 'fast')"),
])
def test_a_bad_line_is_refused_naming_file_and_line(tmp_path: Path, line: str,
                                                    problem: str) -> None:
    f = tmp_path / "bad.params"
    f.write_text(f"EKF2_ACC_NOISE 1.0\n{line}\n")
    with pytest.raises(ValueError) as exc:
        read_px4_params(f)
    assert str(exc.value).startswith(f"{f}:2: ")
    assert problem in str(exc.value)
    with pytest.raises(argparse.ArgumentTypeError, match=f"{f}:2: "):
        px4_params_arg(str(f))


def test_none_means_stock_and_a_missing_file_is_named(tmp_path: Path) -> None:
    assert px4_params_arg("none") == {}
    missing = tmp_path / "nope.params"
    with pytest.raises(argparse.ArgumentTypeError, match=f"{missing}: No such file"):
        px4_params_arg(str(missing))
