"""Tool definitions on the bus, with real processes: the tracker knows its tools.

kf-sim publishes its arrays' definitions as a tracker host would; kf-service, with the
operating-room defaults and no ``arrays:`` in its YAML, uses them: the occlusion
walkthrough of the README names the covered fiducial out of the box, a service that
starts late fetches the definition by query, and a bad definition is refused with its
reason in the log, the state and the metrics.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable

from kf_service.wire import (
    ALERT_DECODER,
    FILTERED_DECODER,
    STATE_DECODER,
    Alert,
    FilteredFrame,
    ServiceState,
    ToolDefinition,
    ToolFiducial,
    encode,
)

from ..conftest import free_port
from .conftest import RunningService, command, wait_until


class Heard:
    """Filtered frames and alerts of the ``sim`` tracker."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames: list[FilteredFrame] = []
        self.alerts: list[tuple[str, Alert]] = []

    def on_filtered(self, _key: str, payload: bytes) -> None:
        with self.lock:
            self.frames.append(FILTERED_DECODER.decode(payload))

    def on_alert(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.alerts.append((key, ALERT_DECODER.decode(payload)))


def state(service: RunningService) -> ServiceState:
    """The service's state reply."""
    with service.client() as bus:
        replies = bus.query(f"kf/service/{service.instance}/state", timeout_s=2.0)
    assert len(replies) == 1
    return STATE_DECODER.decode(replies[0])


def test_the_occlusion_walkthrough_names_the_covered_fiducial_with_no_yaml_geometry(
    kf_service: RunningService,
) -> None:
    heard = Heard()
    with kf_service.client() as ui:
        ui.subscribe("kf/filtered/sim/**", heard.on_filtered)
        ui.subscribe("kf/alerts/sim/**", heard.on_alert)
        time.sleep(0.3)
        sim = subprocess.run(
            [*command("kf-sim"), "--scenario", "occlusion", "--connect", kf_service.endpoint,
             "--lockstep", "--speed", "2"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert sim.returncode == 0, sim.stderr
        time.sleep(0.3)
    occluded = [(key, a.active) for key, a in heard.alerts if a.kind == "occluded" and not a.repeat]
    # The scenario covers fiducial 1 (the default) and takes the cover off again.
    assert occluded == [("kf/alerts/sim/array0/1", True), ("kf/alerts/sim/array0/1", False)]
    assert all(f.pose is not None for f in heard.frames[100:])
    reply = state(kf_service)
    [tool] = [t for t in reply.tools if t.array == "array0"]
    assert (tool.tracker, tool.source, tool.fiducial_ids) == ("sim", "bus", [1, 2, 3, 4])
    assert kf_service.sample("kf_tool_definitions_total", 'outcome="accepted"') == 1


def test_a_service_that_starts_late_fetches_the_definition(
    start_kf_service: Callable[..., RunningService],
) -> None:
    sim_endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = subprocess.Popen(
        [*command("kf-sim"), "--scenario", "static", "--duration", "30", "--listen", sim_endpoint],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        time.sleep(1.0)  # kf-sim has published its definition long before the service
        service = start_kf_service("", "--connect", sim_endpoint)

        def geometry_in_use() -> bool:
            reply = state(service)
            return any(t.source == "bus" for t in reply.tools)

        assert wait_until(geometry_in_use, 10.0), service.log()
        heard = Heard()
        with service.client() as ui:
            ui.subscribe("kf/filtered/sim/**", heard.on_filtered)
            assert wait_until(lambda: len(heard.frames) > 50, 10.0)
        assert heard.frames[-1].pose is not None
    finally:
        sim.terminate()
        sim.wait(timeout=10)
        assert sim.stderr is not None
        sim.stderr.close()


def test_a_bad_definition_is_refused_with_its_reason(kf_service: RunningService) -> None:
    collinear = ToolDefinition(
        [ToolFiducial(i, (10.0 * i, 0.0, 0.0)) for i in (1, 2, 3, 4)], fre_max_mm=0.5
    )
    with kf_service.client() as tracker:
        time.sleep(0.3)
        put = tracker.publisher("kf/geometry/cam0/probe", drop_when_congested=False)
        put(encode(collinear))
        assert wait_until(
            lambda: kf_service.sample("kf_tool_definitions_total", 'outcome="refused"') == 1, 5.0
        )
    reply = state(kf_service)
    [tool] = reply.tools
    assert (tool.tracker, tool.array, tool.source) == ("cam0", "probe", "none")
    assert tool.refused is not None and "one line" in tool.refused
    assert "definition of cam0/probe refused" in kf_service.log()
