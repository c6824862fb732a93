"""SCIP 2.0 codec speed on a real URG-04LX GD reply (682 steps); prints one JSON object.

decode_us_per_scan: ``scip.parse_scan`` (checksums + 6-bit decode) of the 2134-byte capture;
to_metres_us_per_scan: ``hokuyo.scan_from_scip`` (NaN for error codes, beam angles);
encode_us_per_scan: ``scip.encode_scan_reply`` (what the emulator does per scan).
Medians over repeated batches, microseconds per scan.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from drivers import scip
from drivers.hokuyo import scan_from_scip
from drivers.sim.scip_emulator import URG04LX_PARAMETERS

CAPTURE = (
    Path(__file__).resolve().parents[1]
    / "tests"
    / "fixtures"
    / "hokuyo"
    / "urg04lx_fw3.1.04_gd_0044_0725_01.bin"
)


def _median_us(fn, batches: int = 15, per_batch: int = 200) -> float:
    samples = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(per_batch):
            fn()
        samples.append((time.perf_counter() - t0) / per_batch * 1e6)
    return statistics.median(samples)


def main() -> None:
    raw = CAPTURE.read_bytes()
    decoded = scip.parse_scan(raw)
    request = scip.parse_scan_command(b"GD0044072501")
    result = {
        "bytes_per_scan": len(raw),
        "steps_per_scan": int(decoded.ranges_mm.size),
        "decode_us_per_scan": round(_median_us(lambda: scip.parse_scan(raw)), 2),
        "to_metres_us_per_scan": round(
            _median_us(lambda: scan_from_scip(decoded, URG04LX_PARAMETERS, 0.0)), 2
        ),
        "encode_us_per_scan": round(
            _median_us(
                lambda: scip.encode_scan_reply(request, decoded.timestamp_ms, decoded.ranges_mm)
            ),
            2,
        ),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
