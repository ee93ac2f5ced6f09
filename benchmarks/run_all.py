"""`make bench-perf`: every speed benchmark, figures written to runs/perf/*.json."""

from __future__ import annotations

from pathlib import Path


def main() -> int:
    out = Path("runs/perf")
    out.mkdir(parents=True, exist_ok=True)
    from benchmarks import (bench_bus, bench_checkpoint, bench_first_messages, bench_map_error_models, bench_maps,
                            bench_matchers, bench_speed, bench_suitability)

    bench_suitability.main(["--json", str(out / "suitability.json")])
    bench_maps.main(["--json", str(out / "maps.json")])
    bench_matchers.main(["--json", str(out / "matchers.json")])
    bench_map_error_models.main(["--json", str(out / "map_error_models.json")])
    bench_checkpoint.main(["--json", str(out / "checkpoint.json")])
    bench_first_messages.main(["--json", str(out / "first_messages.json")])
    bench_bus.main(["--json", str(out / "bus.json")])
    bench_speed.main(["--json", str(out / "speed.json")])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
