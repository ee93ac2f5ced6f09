"""One deterministic example of every message, and the golden byte fixtures made from them.

``tests/fixtures/messages/<name>.msgpack`` holds ``encode(EXAMPLES[name])``; an
implementation in another language can check its decoder against these files and
the JSON Schemas. Names are the message kinds plus a few variants
(``fix-unmatched``: null covariance; ``map_info-local``: no geographic origin;
``sample-first``, ``sample``, ``sample-missing``: three consecutive samples, the last
without a reading). ``run_info``, ``map_info``, the samples and ``control`` (an
``end_of_stream`` of the *launcher*, which a reader must ignore: only the run's source
ends its stream) describe one small run, the one ``gravnav conformance`` plays first.

Command line::

    python -m messages.examples --write-fixtures tests/fixtures/messages
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from messages.codec import encode
from messages.types import (
    MESSAGE_TYPES,
    Control,
    ErrorReply,
    Fix,
    GravityBatch,
    GravitySample,
    InsBatch,
    InsSolution,
    MapInfo,
    Message,
    Metrics,
    PointReply,
    PointRequest,
    Progress,
    RunInfo,
    Sample,
    ServiceStatus,
    TileReply,
    TileRequest,
    Truth,
    TruthBatch,
)

RUN = "run-0001"
STAMP = 1_700_000_000_123_456_789


def _ins_matrices(k: int) -> dict:
    """The belief INS error model's matrices of example sample ``k`` (12 x 12, exact binary fractions)."""
    P = np.diag([100.0, 100.0, 0.25, 0.25] + [0.0625] * 8) * (1.0 + 0.5 * k)
    if k == 0:
        return {"ins_transition": np.eye(12), "ins_process_noise": np.zeros((12, 12)), "ins_error_covariance": P}
    Phi = np.eye(12)
    Phi[0, 2] = Phi[1, 3] = 30.0 * k  # position error grows with the velocity error over the interval [s]
    return {"ins_transition": Phi, "ins_process_noise": np.diag([0.5, 0.75] + [0.125] * 10) * k,
            "ins_error_covariance": P}


def _header(publisher: str, seq: int) -> dict:
    return {"run_id": RUN, "publisher": publisher, "seq": seq, "stamp_ns": STAMP + seq}


def _examples() -> dict[str, Message]:
    tile_values = np.arange(12, dtype=float).reshape(3, 4) * 0.25 - 1.0
    tile_values[0, 0] = math.nan
    out: list[tuple[str, Message]] = [
        (
            "ins",
            InsSolution(
                **_header("simulator-1", 41),
                t_ns=41_000_000_000,
                position=[1234.5, -678.25],
                velocity=[1.5, -0.125],
                covariance=[[100.0, 2.5], [2.5, 64.0]],
            ),
        ),
        ("gravity", GravitySample(**_header("simulator-1", 7), t_ns=7_000_000_000, anomaly_mgal=-12.375)),
        (
            "truth",
            Truth(**_header("simulator-1", 41), t_ns=41_000_000_000, position=[1200.0, -650.5], velocity=[1.5, 0.0]),
        ),
        (
            "fix",
            Fix(
                **_header("matcher-pc-mapf-gm-1", 3),
                matcher="pc-mapf-gm",
                k=3,
                t_ns=300_000_000_000,
                position=[1201.75, -649.0],
                covariance=[[25.0, -1.0], [-1.0, 16.0]],
                matched=True,
                diagnostics={"ess": 812.5, "scale": 2, "converged": True, "note": "ok"},
                compute_ms=4.25,
            ),
        ),
        (
            "fix-unmatched",
            Fix(
                **_header("matcher-tercom-1", 0),
                matcher="tercom",
                k=0,
                t_ns=100_000_000_000,
                position=[1000.0, -500.0],
                covariance=None,
                matched=False,
                diagnostics={},
                compute_ms=0.0,
            ),
        ),
        (
            "map_info",
            MapInfo(
                **_header("map-1", 0),
                map_name="synthetic",
                content_hash="0123456789abcdef",
                n_scales=3,
                shape=(401, 501),
                x0=-25_000.0,
                y0=-20_000.0,
                dx=100.0,
                dy=100.0,
                lon0=-30.5,
                lat0=45.25,
                sigmas_cells=(4.0, 2.0, 0.0),
                method="bicubic",
            ),
        ),
        (
            "map_info-local",
            MapInfo(
                **_header("map-1", 1),
                map_name="local",
                content_hash="fedcba9876543210",
                n_scales=1,
                shape=(10, 20),
                x0=0.0,
                y0=0.0,
                dx=50.0,
                dy=25.0,
                lon0=None,
                lat0=None,
                sigmas_cells=(0.0,),
                method="bilinear",
            ),
        ),
        (
            "tile_request",
            TileRequest(
                **_header("matcher-pc-mapf-gm-1", 5),
                map_name="synthetic",
                scale=1,
                x_min=-1000.0,
                x_max=2000.0,
                y_min=-1500.0,
                y_max=500.0,
            ),
        ),
        (
            "tile_reply",
            TileReply(
                **_header("map-1", 5),
                map_name="synthetic",
                scale=1,
                x0=-1000.0,
                y0=-1500.0,
                dx=100.0,
                dy=100.0,
                values=tile_values,
                suitability=np.linspace(0.0, 1.0, 12).reshape(3, 4),
            ),
        ),
        (
            "point_request",
            PointRequest(
                **_header("matcher-sitan-1", 2),
                map_name="synthetic",
                scale=2,
                points=[[0.0, 0.0], [150.5, -20.25], [1e9, 0.0]],
            ),
        ),
        (
            "point_reply",
            PointReply(
                **_header("map-1", 2),
                values=[3.5, -1.25, math.nan],
                gradients=[[0.01, -0.02], [0.0, 0.005], [math.nan, math.nan]],
            ),
        ),
        ("error", ErrorReply(**_header("map-1", 6), code="outside_map", message="box lies outside the map extent")),
        ("metrics", Metrics(**_header("evaluator-1", 3), matcher="pc-mapf-gm", k=3, error_m=12.5, rmse_m=20.25, n=4)),
        ("control", Control(**_header("launcher-1", 1), command="end_of_stream", detail={"ins": 999, "gravity": 999})),
        (
            "status",
            ServiceStatus(
                **_header("matcher-pc-mapf-gm-1", 9),
                service="matcher-pc-mapf-gm",
                state="running",
                received=2000,
                published=40,
                dropped_malformed=1,
                gaps=0,
                detail={"matcher": "pc-mapf-gm", "particles": 1000, "load": 0.5, "cached_tiles": True},
            ),
        ),
        (
            "run_info",
            RunInfo(
                **_header("simulator-1", 0),
                scenario="synthetic-default",
                seed=20240501,
                config_json='{"seed": 20240501, "matchers": ["pc-mapf-gm", "tercom"]}',
                matchers=("pc-mapf-gm", "tercom"),
                map_name="synthetic",
                duration_ns=3_600_000_000_000,
                sample_rate_hz=1.0,
                match_interval_s=60.0,
                belief_map_error_sigma_mgal=1.0,
                belief_map_error_correlation_m=5000.0,
                belief_gravimeter_sigma_mgal=0.5,
                belief_datum_mgal=0.0,
                belief_datum_sigma_mgal=10.0,
                belief_ins_gyro_bias_deg_h=0.005,
                belief_ins_accel_bias_ug=10.0,
                belief_ins_gyro_arw_deg_sqrt_h=0.001,
                belief_ins_accel_vrw_ug_sqrt_hz=1.0,
                belief_ins_bias_correlation_time_s=None,
                belief_ins_initial_position_sigma_m=10.0,
                belief_ins_initial_velocity_sigma_ms=0.01,
                belief_ins_initial_tilt_sigma_deg=0.0006,
                belief_ins_initial_heading_sigma_deg=0.02,
            ),
        ),
        # three consecutive samples of the run above (interval 60 s at 1 Hz), from its source
        (
            "sample-first",
            Sample(
                **_header("simulator-1", 0),
                k=0,
                t_ns=0,
                end_t_ns=0,
                ins_position=[1234.5, -678.25],
                ins_covariance=[[100.0, 0.0], [0.0, 100.0]],
                ins_displacement=[0.0, 0.0],
                ins_increment_covariance=[[0.0, 0.0], [0.0, 0.0]],
                anomaly_mgal=-12.375,
                n_readings=1,
                dt_s=60.0,
                speed_m_s=2.5,
                **_ins_matrices(0),
            ),
        ),
        (
            "sample",
            Sample(
                **_header("simulator-1", 1),
                k=1,
                t_ns=30_000_000_000,
                end_t_ns=60_000_000_000,
                ins_position=[1309.5, -678.25],
                ins_covariance=[[100.5, 0.25], [0.25, 100.75]],
                ins_displacement=[75.0, 0.0],
                ins_increment_covariance=[[0.5, 0.125], [0.125, 0.75]],
                anomaly_mgal=-11.5,
                n_readings=60,
                dt_s=30.0,
                speed_m_s=2.5,
                **_ins_matrices(1),
            ),
        ),
        (
            "sample-missing",
            Sample(
                **_header("simulator-1", 2),
                k=2,
                t_ns=90_000_000_000,
                end_t_ns=120_000_000_000,
                ins_position=[1459.5, -678.25],
                ins_covariance=[[102.0, 1.0], [1.0, 103.0]],
                ins_displacement=[150.0, 0.0],
                ins_increment_covariance=[[1.5, 0.75], [0.75, 2.25]],
                anomaly_mgal=math.nan,
                n_readings=0,
                dt_s=60.0,
                speed_m_s=2.5,
                **_ins_matrices(2),
            ),
        ),
        ("progress", Progress(**_header("matcher-pc-mapf-gm-1", 12), service="matcher-pc-mapf-gm", epochs=1200,
                              t_ns=1_199_000_000_000, done=False)),
        (
            "ins_batch",
            InsBatch(
                **_header("simulator-1", 2),
                t_ns=[120_000_000_000, 121_000_000_000, 122_000_000_000],
                position=[[1234.5, -678.25], [1237.0, -678.25], [1239.5, -678.0]],
                velocity=[[2.5, 0.0], [2.5, 0.0], [2.5, 0.25]],
                covariance=[[[100.0, 0.0], [0.0, 100.0]], [[100.5, 0.25], [0.25, 100.75]],
                            [[101.0, 0.5], [0.5, 101.5]]],
            ),
        ),
        ("gravity_batch", GravityBatch(**_header("simulator-1", 2), t_ns=[120_000_000_000, 121_000_000_000, 122_000_000_000],
                                       anomaly_mgal=[-12.375, math.nan, -12.5])),
        (
            "truth_batch",
            TruthBatch(**_header("simulator-1", 2), t_ns=[120_000_000_000, 121_000_000_000, 122_000_000_000],
                       position=[[1200.0, -650.5], [1202.5, -650.5], [1205.0, -650.25]],
                       velocity=[[2.5, 0.0], [2.5, 0.0], [2.5, 0.25]]),
        ),
    ]
    return dict(out)


#: Example message by fixture name (every kind at least once).
EXAMPLES: dict[str, Message] = _examples()
assert {m.KIND for m in EXAMPLES.values()} == {c.KIND for c in MESSAGE_TYPES}


def write_fixtures(directory: Path) -> list[Path]:
    """Write ``<name>.msgpack`` = ``encode(example)`` for every example into ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, msg in EXAMPLES.items():
        path = directory / f"{name}.msgpack"
        path.write_bytes(encode(msg))
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m messages.examples", description="Write the golden message fixtures.")
    parser.add_argument("--write-fixtures", type=Path, required=True, metavar="DIR", help="output directory")
    args = parser.parse_args(argv)
    for path in write_fixtures(args.write_fixtures):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
