"""NorthStar 2 link figures; prints ONE JSON object.

* decoder_mb_s: FrameDecoder throughput on a stream of 6-spot REPORT frames [MB/s];
* model_us: NorthStarModel.measure cost [us];
* start_s: driver start-up against the pty emulator [s];
* latency_ms: emulator measure() call -> pose decoded by the driver (median, max) [ms];
* report_hz: poses per second seen by the driver.
"""

from __future__ import annotations

import json
import statistics
import time

from drivers import ns2_protocol as p
from drivers.northstar import NorthStarDriver
from drivers.sim.northstar_emulator import NorthStarEmulator
from drivers.sim.northstar_model import NorthStarMeasurement, NorthStarModel, NorthStarRoom


def decoder_throughput(n: int = 20000) -> float:
    spots = [p.Spot(i, 0.1 * k - 0.3, 0.05 * k, 1000 + k) for k, i in enumerate(p.DAEMON_SPOT_IDS)]
    frame = p.encode_frame(p.encode_tlvs([p.container(p.REPORT, p.spot_position_tlv(spots))]))
    stream = frame * n
    t0 = time.perf_counter()
    out = p.FrameDecoder().feed(stream)
    dt = time.perf_counter() - t0
    if len(out) != n:
        raise RuntimeError(f"decoded {len(out)} of {n} frames")
    return len(stream) / dt / 1e6


def model_cost(n: int = 20000) -> float:
    model = NorthStarModel([NorthStarRoom(3, 0.0, 0.0, 0.0, 2.8, 4.0)], seed=0)
    t0 = time.perf_counter()
    for i in range(n):
        model.measure(0.001 * i % 2.0, 0.5, 0.1)
    return (time.perf_counter() - t0) / n * 1e6


def link(duration_s: float = 3.0) -> dict[str, float]:
    sent: dict[tuple[int, int], float] = {}
    counter = [0]

    def measure() -> NorthStarMeasurement:
        counter[0] += 1
        mags = (1000 + counter[0] % 50000, 900)
        sent[mags] = time.monotonic()
        return NorthStarMeasurement(0.2, 0.4, -0.1, 2, mags, 3, True)

    with NorthStarEmulator(measure) as em:
        t0 = time.monotonic()
        drv = NorthStarDriver(em.device_path)
        drv.start()
        start_s = time.monotonic() - t0
        lat: list[float] = []
        t_end = time.monotonic() + duration_s
        n = 0
        while time.monotonic() < t_end:
            pose = drv.read(timeout_s=1.0)
            if pose.magnitudes in sent:
                lat.append((pose.host_time_s - sent[pose.magnitudes]) * 1e3)
                n += 1
        drv.close()
    return {
        "start_s": round(start_s, 4),
        "latency_ms_median": round(statistics.median(lat), 3),
        "latency_ms_max": round(max(lat), 3),
        "report_hz": round(n / duration_s, 2),
    }


if __name__ == "__main__":
    figures = {
        "decoder_mb_s": round(decoder_throughput(), 3),
        "model_us": round(model_cost(), 2),
        **link(),
    }
    print(json.dumps(figures))
