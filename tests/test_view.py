"""The view a recording opens in: the designed layout in a real browser (`mars view --png`:
Rerun's web viewer in headless Chromium, software GL), and the events a flight leaves on the
simulator's clock.

The picture is judged by what a reader would see, through the fixed colours the layout gives
its series (`flightstack.records.layout`): Rerun's own choice of colours is a hash of the entity
path, so our exact colours in our places mean our layout. The flight is the demo's configuration
(2x1, circle), in lockstep and 12 s long with the leader logging at 100 Hz, so that the software
renderer settles in about a minute (the full 30 s demo at 500 Hz takes 3-4 min, measured).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from flightstack.cli.snapshot import SnapshotError, find_browser
from flightstack.records.layout import (
    ESTIMATE_RGB,
    REFERENCE_RGB,
    ROTOR_RGB,
    TRUTH_RGB,
    TRUTH_UNIT_RGB,
    lighter,
)
from flightstack.records.tables import read_series
from tests.conftest import free_udp_base, run_mars

pytestmark = [
    pytest.mark.concurrent,  # judges nothing on the wall clock (its flights are in lockstep)
    pytest.mark.timeout(900),  # a flight and a software-rendered browser page
]


def _base() -> int:
    return free_udp_base(170, lo=21000, hi=60000) + 20


def _fly(folder: Path, *extra: str) -> Path:
    log = folder / "f.rrd"
    r = run_mars("fly", "--lockstep", "--log-rate", "100", "--base-port", str(_base()),
                 "--log", str(log), *extra, timeout_s=240)
    assert log.is_file() and (folder / "f-truth.rrd").is_file(), r.stderr[-3000:]
    return log


def _serving(folder: Path) -> list[psutil.Process]:
    """Processes still holding one of ``folder``'s recordings (a viewer's server) or started
    for it."""
    out = []
    for p in psutil.process_iter(["cmdline"]):
        with contextlib.suppress(psutil.Error):
            if any(str(folder) in a for a in p.info["cmdline"] or ()):
                out.append(p)
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    try:
        find_browser()
    except SnapshotError as exc:  # `make test` installs it; a bare pytest may not have it
        pytest.fail(f"{exc}")
    folder = tmp_path_factory.mktemp("view")
    return _fly(folder, "--duration", "12")


@pytest.fixture(scope="module")
def picture(recording) -> np.ndarray:
    folder = recording.parent
    out = folder / "view.png"
    r = run_mars("view", "--png", str(out), str(recording), str(folder / "f-truth.rrd"),
                 timeout_s=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "(settled," in r.stdout, r.stdout
    assert _serving(folder) == []  # a successful view leaves nothing running
    import matplotlib.image as mpimg

    return (mpimg.imread(out)[:, :, :3] * 255).round().astype(int)


def _exact(im: np.ndarray, rgb: tuple[int, int, int]) -> np.ndarray:
    return np.abs(im - np.array(rgb)).max(axis=2) == 0


def test_the_view_is_drawn(picture) -> None:
    """Not a blank page or the loading screen: the viewer's white panels and many colours."""
    assert picture.shape == (900, 1600, 3)
    white = _exact(picture, (255, 255, 255)).mean()
    assert 0.2 < white < 0.95  # measured 0.55 (the loading screen is dark: 0)
    assert len(np.unique(picture.reshape(-1, 3), axis=0)) > 2000  # measured about 9000


def test_the_plots_are_ours_with_estimate_reference_and_truth_in_their_colours(picture) -> None:
    """The plots' right part holds our three series colours (lines and legends of the six
    position and attitude plots; measured 250-1900 pixels each at 1600x900)."""
    plots = picture[:, 640:]
    for rgb in (ESTIMATE_RGB, REFERENCE_RGB, TRUTH_RGB):
        assert _exact(plots, rgb).sum() > 150, rgb


def test_each_unit_has_its_own_rotor_plot_with_four_rotor_colours(picture) -> None:
    """The rotor colours (commanded and lighter true) fill two plots side by side, one per
    unit of the 2x1, each holding all four rotors' colours."""
    plots = picture[:, 640:]
    rotors = np.zeros(plots.shape[:2], bool)
    for rgb in ROTOR_RGB:
        rotors |= _exact(plots, rgb) | _exact(plots, lighter(rgb))
    cols = np.unique(np.nonzero(rotors)[1])
    cuts = np.nonzero(np.diff(cols) > 12)[0]  # the frame between two plots: about 20 px
    spans = list(zip(np.r_[cols[0], cols[cuts + 1]], np.r_[cols[cuts], cols[-1]], strict=True))
    # the spool-up's second at idle lies on a plot's time axis, which hides most of it: a
    # sliver of a few columns (measured 8 px) apart from the rest of its plot
    spans = [(a, b) for a, b in spans if b - a > 100]
    assert len(spans) == 2, spans
    for a, b in spans:
        assert b - a > 300  # each plot spans about 450 px of the 960 px wide right part
        for rgb in ROTOR_RGB:
            assert _exact(plots[:, a:b + 1], rgb).sum() > 20, (a, b, rgb)


def test_the_world_is_upright(picture) -> None:
    """In the 3D view (left part), the reference circle flown 1 m above the take-off point is
    drawn above the units standing on the ground (the truth's solid boxes): NED shown with
    up on top. Upside down, the circle would be drawn below them."""
    world = picture[40:460, :640]
    g = world.astype(int)
    r0, g0, b0 = TRUTH_UNIT_RGB
    boxes = (g[:, :, 1] > g[:, :, 0] + 40) & (g[:, :, 1] > g[:, :, 2] + 40)  # shaded green
    circle = _exact(world, REFERENCE_RGB)
    assert boxes.sum() > 500 and circle.sum() > 200  # measured 3700 and 740
    assert np.nonzero(circle)[0].mean() < np.nonzero(boxes)[0].mean() - 40  # measured 116 px
    assert g0 > r0 + 40 and g0 > b0 + 40  # the boxes' colour is the green looked for


def test_a_view_ended_by_sigterm_leaves_no_process_behind(recording, tmp_path) -> None:
    """SIGTERM while the browser draws (every process it started is known by then: the
    viewer's server and Playwright's browser): it exits 130 and within 10 s none of them is
    left (they are ended in the command's clean-up; the server also dies with it)."""
    folder = recording.parent
    cmd = [sys.executable, "-m", "flightstack.cli", "view", "--png", str(tmp_path / "v.png"),
           str(recording), str(folder / "f-truth.rrd")]
    started: list[psutil.Process] = []
    view = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        me = psutil.Process(view.pid)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and view.poll() is None:
            started = me.children(recursive=True)
            if any("chrom" in p.name().lower() for p in started if p.is_running()):
                break
            time.sleep(0.5)
        assert view.poll() is None, "the view ended before its browser started"
        time.sleep(3.0)  # the page loading
        started = me.children(recursive=True)
        os.kill(view.pid, signal.SIGTERM)
        _, err = view.communicate(timeout=30)
        assert view.returncode == 130, err[-2000:]
        _, alive = psutil.wait_procs(started, timeout=10)
        assert alive == [], [(p.pid, p.name()) for p in alive]
        assert _serving(folder) == []
        assert not (tmp_path / "v.png").exists()  # nothing half-written
    finally:  # whatever was judged, nothing of it outlives the test
        if view.poll() is None:
            view.kill()
            view.wait()
        for p in started:
            with contextlib.suppress(psutil.Error):
                p.kill()


def _events(log: Path) -> list[tuple[float, str, str]]:
    series, _ = read_series([log, log.with_name("f-truth.rrd")])
    out = [(float(t), s.entity, str(v)) for s in series if s.entity.endswith("events")
           for t, v in zip(s.time_s, s.columns["text"], strict=True)]
    return sorted(out)


def test_a_motion_capture_loss_leaves_each_step_of_the_flight_in_the_events(tmp_path) -> None:
    """``--fault mocap-loss@8`` (for good): take-off, the mission's segment, the loss at 8 s
    (the simulator's clock), the landing once motion capture was silent for the supervisor's
    0.2 s, the touchdown and the disarm, in that order, each at its time."""
    events = _events(_fly(tmp_path, "--duration", "14", "--fault", "mocap-loss@8"))

    def first(text: str) -> float:
        return next(t for t, _, e in events if text in e)

    spoolup, ramp = first("phase: spool-up"), first("phase: ramp")
    liftoff, seen = first("lift-off (tilt"), first("lift-off at")  # the truth's, the leader's
    takeoff = first("phase: takeoff")
    circle, lost = first("phase: segment0:circle"), first("fault: motion capture lost")
    landing = first("landing now: motion capture silent")
    touchdown, disarmed = first("touchdown at"), first("disarmed")
    # the spool-up's 1 s at idle, then the ramp until the leader sees the lift-off (1.5 cm
    # up), the mission's take-off from there; the truth's "lift-off" is the body 10 cm up
    # (measured 2.63 and 2.93 s)
    assert ramp - spoolup == pytest.approx(1.0, abs=0.003)
    assert ramp < seen == takeoff < liftoff < seen + 1.0
    assert seen < ramp + 2.0  # the ramp's top, 130 % of the hover thrust, 2 s after its start
    # the mission joined where its take-off climbs as the body does: its 3 s take-off ends
    # less than 3 s after lift-off was seen
    assert seen + 2.0 < circle < seen + 3.0
    assert lost == pytest.approx(8.0, abs=0.002)  # one simulator period
    # the supervisor's state_loss_s (0.2 s) after the newest sample, which is up to one
    # motion-capture period (120 Hz) older than the loss; found within a control period (2 ms)
    assert 0.2 - 1 / 120 - 0.002 <= landing - lost <= 0.2 + 0.002  # measured 0.192
    assert landing < touchdown < disarmed
    assert any("flight over: landed after state loss" in e for _, _, e in events)


def test_the_picture_waits_for_the_data_not_only_for_stillness() -> None:
    """A view settles only once it shows data: the demo's picture (2.5 % of its pixels
    coloured) does; the layout with no data streamed in yet, white panels and the viewer's own
    blue buttons (0.13 % coloured, as rendered here with an empty recording), does not."""
    import io

    from PIL import Image

    from flightstack.cli.snapshot import _drawn

    demo = (Path(__file__).resolve().parent.parent / "docs" / "demo-view.png").read_bytes()
    assert _drawn(demo)
    empty = np.full((900, 1600, 3), 255, dtype=np.uint8)
    empty[:40] = 240  # the viewer's top bar
    empty[850:855, :300] = (31, 119, 180)  # a few blue buttons: 0.1 % of the picture
    buf = io.BytesIO()
    Image.fromarray(empty).save(buf, format="PNG")
    assert not _drawn(buf.getvalue())
