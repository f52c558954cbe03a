"""The Rerun view: a real .rrd written by the CLI, read back with Rerun's own reader."""

from __future__ import annotations

import numpy as np
import pytest

from .util import run_cli


def rrd_rows(path) -> dict[str, list]:
    """entity path -> list of (frame, values) of its non-static rows."""
    from rerun.chunk import RrdReader
    out: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        names = rb.schema.names
        frames = rb.column("frame").to_pylist() if "frame" in names else [None] * rb.num_rows
        data = sorted((n for n in names if ":" in n),
                      key=lambda n: not n.endswith((":scalars", ":text")))
        values = rb.column(data[0]).to_pylist() if data else [None] * rb.num_rows
        rows = out.setdefault(chunk.entity_path, [])
        if not chunk.is_static:
            rows.extend(zip(frames, values))
    return out


def test_rrd_holds_images_pinhole_face_nose_and_heights(tmp_path, step_recording):
    proc = run_cli("--source", str(step_recording), "--fast", "--no-zenoh", "--csv", "h.csv",
                   "--rerun-save", "view.rrd", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = rrd_rows(tmp_path / "view.rrd")
    for entity in ("/world/camera", "/world/camera/depth", "/world/camera/rgb",
                   "/world/camera/face", "/world/camera/nose", "/world/nose_points",
                   "/height/ok", "/height/held", "/height/truth", "/events"):
        assert entity in rows, entity
    n = 40
    assert len(rows["/world/camera/depth"]) == n and len(rows["/world/camera/rgb"]) == n
    # The heights in the view are the published ones, frame by frame.
    csv = [line.split(",") for line in (tmp_path / "h.csv").read_text().splitlines()[1:]]
    ok = {int(r[0]): float(r[2]) for r in csv if r[3] == "ok"}
    logged = {f: v[0] for f, v in rows["/height/ok"]}
    assert logged.keys() == ok.keys()
    np.testing.assert_allclose([logged[k] for k in sorted(ok)], [ok[k] for k in sorted(ok)], atol=1e-4)
    assert sorted(f for f, _ in rows["/height/held"]) == [25, 26, 27]


def test_images_can_be_thinned_and_bad_rerun_options_refused(tmp_path, step_recording):
    proc = run_cli("--source", str(step_recording), "--fast", "--no-zenoh", "--max-frames", "20",
                   "--rerun-save", "thin.rrd", "--rerun-images-every", "5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    rows = rrd_rows(tmp_path / "thin.rrd")
    assert sorted(f for f, _ in rows["/world/camera/depth"]) == [0, 5, 10, 15]
    assert len(rows["/height/ok"]) == 20
    for bad in (["--rerun-save", "x.txt"], ["--rerun-images-every", "0", "--rerun-save", "a.rrd"]):
        proc = run_cli("--source", str(step_recording), "--no-zenoh", *bad, cwd=tmp_path)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_controller_logs_setpoint_valve_twin_and_faults(tmp_path):
    """No tracker running: the controller holds the valves, says so, and logs it all."""
    from .test_publish import free_port
    proc = run_cli("controller", "--setpoint-mm", "250", "--valve", "sim", "--seconds", "1.5",
                   "--zenoh-endpoint", f"tcp/127.0.0.1:{free_port()}", "--rerun-save", "c.rrd",
                   cwd=tmp_path, timeout=60)
    assert proc.returncode == 0, proc.stderr
    rows = rrd_rows(tmp_path / "c.rrd")
    setpoints = [v[0] for _, v in rows["/control/setpoint_mm"]]
    assert len(setpoints) >= 10 and set(setpoints) == {250.0}
    assert "/control/valve_u" in rows and "/control/twin_height_mm" in rows
    events = [v[0] for _, v in rows["/events"]]
    assert any("fault" in e for e in events), events


def listening_addresses(port: int) -> list[str]:
    """IPv4/IPv6 addresses with a TCP listener on `port`, from /proc/net/tcp{,6}."""
    import ipaddress
    out = []
    for name, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        try:
            lines = open(name).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                raw = bytes.fromhex(addr)
                # The kernel prints each 32-bit word in host (little-endian) order.
                raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
                out.append(str(ipaddress.ip_address(raw)))
    return out


@pytest.mark.timeout(120)
def test_served_viewer_listens_on_loopback_only_and_stops_with_the_tracker(tmp_path, step_recording):
    import socket
    import subprocess
    import sys
    import time

    from .test_publish import free_port
    from .util import REPO
    port, web_port = free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "tracker", "--source", str(step_recording), "--no-zenoh",
         "--rerun-serve", str(web_port), "--rerun-port", str(port)],
        cwd=tmp_path, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "CI": "true"},
        stderr=subprocess.PIPE, text=True)
    try:
        seen = False
        end = time.monotonic() + 20
        while time.monotonic() < end and proc.poll() is None and not seen:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                    seen = True
            except OSError:
                time.sleep(0.05)
        assert seen, "the served viewer never listened on 127.0.0.1"
        # Not on any other address of this machine: bound to loopback, not 0.0.0.0.
        assert listening_addresses(port) == ["127.0.0.1"]
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"Rerun web viewer on http://127.0.0.1:{web_port}" in err
    # The tracker stops the viewer on its way out; the kernel may take a moment to close it.
    end = time.monotonic() + 10
    while listening_addresses(port) and time.monotonic() < end:
        time.sleep(0.05)
    assert not listening_addresses(port), "the viewer server outlived the tracker"


@pytest.mark.timeout(180)
def test_controller_logs_on_the_trackers_capture_clock(tmp_path):
    """Set-point and valve rows carry the capture time of the heights they acted on."""
    import subprocess
    import sys
    import time

    from rerun.chunk import RrdReader

    from tracker.transport import zenoh_io
    from tracker.transport.messages import Reading

    from .test_publish import free_port
    from .util import REPO
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh_io.open_session(zenoh_io.make_config(None, listen=endpoint))
    pub = zenoh_io.ZenohPublisher(session)
    ctl = subprocess.Popen(
        [sys.executable, "-m", "tracker", "controller", "--setpoint-mm", "250", "--valve", "null",
         "--seconds", "4", "--zenoh-endpoint", endpoint, "--rerun-save", "c.rrd"],
        cwd=tmp_path, env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
        stderr=subprocess.PIPE, text=True)
    t0 = 5000.0   # a recording's clock, far from the wall clock
    i = 0
    try:
        # Publish at 30 Hz for as long as the controller runs (its start-up time varies with
        # the machine's load), bounded in time.
        end = time.monotonic() + 90
        while ctl.poll() is None and time.monotonic() < end:
            pub.publish(Reading(i, t0 + i / 30, 246.0, "ok", 464.0))
            i += 1
            time.sleep(1 / 30)
        _, err = ctl.communicate(timeout=30)
    finally:
        pub.close()
        session.close()
    assert ctl.returncode == 0, err
    times = []
    for chunk in RrdReader(tmp_path / "c.rrd").stream():
        if chunk.entity_path == "/control/setpoint_mm" and not chunk.is_static:
            rb = chunk.to_record_batch()
            if "capture_time" in rb.schema.names:
                col = rb.column("capture_time").cast("int64")   # nanoseconds
                times += [v / 1e9 for v in col.to_pylist() if v is not None]
    assert len(times) >= 10, err
    assert all(t0 <= t <= t0 + i / 30 for t in times), times[:5]
