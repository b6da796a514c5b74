"""The dashboard: blueprint against a real recording, .rbl round trip, `derivscope view`,
and the web viewer in headless Chromium."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import rerun.chunk as rc

from plant.sources import SimulatedRig
from service.core.config import ServiceConfig
from service.live import demo
from viewer import blueprint, style, view

from . import browser, rrd
from .procs import derivscope_cmd, derivscope_main

VIEWS_PER_RIG = 13  # 3 signals, 2 errors, 4 metrics, table, 2 bar charts, log


@pytest.fixture(scope="module")
def two_rig_recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "two.rrd"
    res = demo.run(SimulatedRig(duration=2.0, rigs=2), ServiceConfig(), rrd=out, log=lambda m: None)
    assert res.complete
    return out


def _entity_paths(path: Path) -> set[str]:
    return {str(p).strip("/") for p in rc.RrdReader(str(path)).store().schema().entity_paths()}


def test_blueprint_for_one_and_several_rigs():
    one = blueprint.build(["rig0"])
    assert len(blueprint.view_origins(one)) == VIEWS_PER_RIG
    assert type(one.root_container).__name__ == "Vertical"
    three = blueprint.build(["a", "b", "c"])
    assert type(three.root_container).__name__ == "Tabs"
    assert [str(c.name) for c in three.root_container.contents] == ["a", "b", "c"]
    origins = blueprint.view_origins(three)
    assert len(origins) == 3 * VIEWS_PER_RIG and len(set(origins)) == len(origins)


def test_every_view_points_at_what_the_service_logs(two_rig_recording):
    rigs = view.rigs_in(two_rig_recording)
    assert rigs == ["rig0", "rig1"]
    logged = _entity_paths(two_rig_recording)
    for origin in blueprint.view_origins(blueprint.build(rigs)):
        assert any(p == origin or p.startswith(origin + "/") for p in logged), origin
    # every method's estimate is a series of the velocity view's entity
    series = rrd.scalars(two_rig_recording)
    for m in ServiceConfig().methods:
        assert len(series[f"/rig/rig1/velocity/{m.name}"][0]) > 1000


def test_current_figures_are_of_the_recordings_end_and_name_every_method(two_rig_recording):
    """The table's last version is of the last figures (the recording runs to 2 s), every
    method with its figures; a bar per method, its own entity, place and colour."""
    methods = [m.name for m in ServiceConfig().methods]
    series = rrd.scalars(two_rig_recording)
    last_t = series["/rig/rig0/metrics/mse/velocity/backward"][0][-1]
    table = rrd.texts(two_rig_recording, "TextDocument:text")["/rig/rig0/summary"][-1]
    assert f"at t = {last_t:.2f} s" in table and last_t > 1.5, (last_t, table)
    rows = [ln for ln in table.splitlines() if ln.startswith("| ") and "method" not in ln]
    assert [r.split("|")[1].strip() for r in rows] == methods
    cells = [c.strip("* ") for r in rows for c in r.split("|")[2:-1]]
    assert len(cells) == 4 * len(methods) and all(float(c) > 0 for c in cells), table
    bars = rrd.bar_charts(two_rig_recording)
    for qi, q in enumerate(("velocity", "acceleration")):
        for i, m in enumerate(methods):
            got = bars[f"/rig/rig0/bars/{q}/{m}"]
            assert got["abscissa"] == [float(i)]
            assert got["color"] == style.method_color(i)
            mse = float(rows[i].split("|")[2 + 2 * qi].strip("* "))  # the table's MSE
            assert f"{got['values'][-1]:.3e}" == f"{mse:.3e}", (q, m)


def test_recording_carries_the_blueprint(two_rig_recording):
    assert rc.RrdReader(str(two_rig_recording)).blueprints()


def test_rbl_round_trips(tmp_path, two_rig_recording):
    path = tmp_path / "dash.rbl"
    # (`view` run in the test's process: the file it writes is checked)
    proc = derivscope_main("view", str(two_rig_recording), "--save-blueprint", str(path))
    assert proc.returncode == 0, proc.stderr
    assert rrd.blueprint_origins(path) == set(
        blueprint.view_origins(blueprint.build(["rig0", "rig1"]))
    )


def test_live_blueprint_scrolls():
    live = blueprint.build(["rig0"], live_window=7.0)
    ts = live.root_container.contents[0].contents[0]
    ranges = ts.properties["VisibleTimeRanges"]  # the last 7 s before the time cursor
    assert "-7000000000" in str(ranges) and "'end': 0" in str(ranges)
    whole = blueprint.build(["rig0"]).root_container.contents[0].contents[0]
    assert "VisibleTimeRanges" not in whole.properties  # a recording opens on its range


def test_view_without_display_points_to_web(tmp_path, two_rig_recording, monkeypatch):
    # (the refusals run in the test's process, without a display in its environment)
    for name in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(name, raising=False)
    proc = derivscope_main("view", str(two_rig_recording))
    assert proc.returncode == 2 and "no display" in proc.stderr and "--web" in proc.stderr
    bad = tmp_path / "nope.rrd"
    proc = derivscope_main("view", str(bad), "--web")
    assert proc.returncode == 2 and "no such recording" in proc.stderr


def test_web_viewer_draws_the_dashboard_in_headless_chromium(tmp_path, two_rig_recording):
    if not browser.available():
        if os.environ.get("CI"):
            pytest.fail("chromium and chromium-driver must be installed in CI (.ci/run does)")
        pytest.skip("Debian chromium + chromium-driver not installed")
    artefacts = Path(os.environ.get("DERIVSCOPE_ARTIFACTS", tmp_path))
    artefacts.mkdir(parents=True, exist_ok=True)
    shot = artefacts / "dashboard.png"
    # every method's colour: lines drawn over each other still count
    colour = [style.method_color(i) for i in range(len(ServiceConfig().methods))]
    # one Chromium for both pages: one start, and the viewer's code compiled once
    with view.serve_web(recording=two_rig_recording) as web, browser.chromium() as page:
        assert web.url.startswith("http://127.0.0.1:")
        png, drawn, note = page.screenshot_when(web.url, colour, out=shot, settle=5.0)
        assert drawn, f"{note}; screenshot in {shot}: {browser.count_colour(png, colour)}"
        # negative control: the same viewer without a recording shows no dashboard (in
        # 8 s of the app running: the recording above is drawn by its first screenshot then)
        welcome = web.url.split("?")[0] + "?renderer=webgl&persist=0"
        png2, drawn2, note2 = page.screenshot_when(welcome, colour, timeout=90, running_for=8)
        assert note2 == "running 8 s, not drawn", note2
        assert png2 and not drawn2
    assert browser.plots_drawn(shot.read_bytes(), colour)
    if os.environ.get("DERIVSCOPE_README_SHOT"):
        shutil.copy(shot, os.environ["DERIVSCOPE_README_SHOT"])


def test_view_web_command_serves_on_loopback_and_stops_its_group(two_rig_recording):
    import signal
    import urllib.request

    from .procs import running

    with running(derivscope_cmd("view", "--web", str(two_rig_recording))) as proc:
        line = proc.stdout.readline()
        assert line.startswith("web viewer: open http://127.0.0.1:"), line
        url = line.split("open ", 1)[1].split(" in a browser")[0]
        with urllib.request.urlopen(url.split("?")[0], timeout=30) as resp:
            assert resp.status == 200 and b"<html" in resp.read(2000).lower()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        assert proc.returncode == 0
    port = int(url.split(":")[2].split("/")[0])
    import socket

    with socket.socket() as s:  # the viewer's whole process group is gone: port free
        s.bind(("127.0.0.1", port))


def _blueprint_components(path: Path) -> set[str]:
    r = rc.RrdReader(str(path))
    names: set[str] = set()
    for bp in r.blueprints():
        for ch in r.store(store=bp).stream().to_chunks():
            names |= set(ch.to_record_batch().schema.names)
    return names


@pytest.mark.parametrize("live", [True, False])
def test_the_service_sends_a_scrolling_blueprint_only_to_live_sinks(tmp_path, live):
    from service.core.recording.rerun_writer import RerunRecorder, open_recording

    path = tmp_path / "bp.rrd"
    rec, _ = open_recording(rrd=path, say=lambda m: None)
    recorder = RerunRecorder(rec, ["backward"])
    blueprint.attach_blueprint(recorder, live_window=10.0 if live else None)
    recorder.add_rig("rig7")  # a new rig: the blueprint is sent again, with its tab
    recorder.close()
    names = _blueprint_components(path)
    assert "ViewBlueprint:space_origin" in names
    assert any("VisibleTimeRange" in n for n in names) == live


def test_a_new_rig_adds_its_tab_without_resending_the_others(tmp_path):
    from service.core.recording.rerun_writer import RerunRecorder, open_recording

    path = tmp_path / "bp.rrd"
    rec, _ = open_recording(rrd=path, say=lambda m: None)
    recorder = RerunRecorder(rec, ["backward"])
    blueprint.attach_blueprint(recorder)
    for rig in ["a", "b", "c"]:
        recorder.add_rig(rig)
        recorder._maybe_send_blueprint(force=True)  # past the debounce: one send per rig
    recorder.close()
    r = rc.RrdReader(str(path))
    assert len(r.blueprints()) == 1  # one store, updated
    views, tabs = 0, []
    for ch in r.store(store=r.blueprints()[0]).stream().to_chunks():
        rb = ch.to_record_batch()
        if "ViewBlueprint:space_origin" in rb.schema.names:
            views += rb.num_rows
        if "ContainerBlueprint:container_kind" in rb.schema.names:
            for kind, contents in zip(
                rb.column("ContainerBlueprint:container_kind").to_pylist(),
                rb.column("ContainerBlueprint:contents").to_pylist(),
                strict=True,
            ):
                if kind == [1]:  # ContainerKind.Tabs: the root
                    tabs.append(len(contents))
    assert views == 3 * VIEWS_PER_RIG  # each rig's views logged once
    assert sorted(tabs) == [1, 2, 3]  # the list of tabs grows a rig at a time
    assert rrd.blueprint_origins(path) == set(
        blueprint.view_origins(blueprint.build(["a", "b", "c"]))
    )
