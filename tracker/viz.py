"""The Rerun view: colour, depth, face box, nose region, heights and the controller on one timeline."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .paths import check_outputs

APP_ID = "tracker"
# Entity paths, shared by the tracker and the controller process so their logs line up.
CAMERA = "world/camera"
NOSE_3D = "world/nose_points"
HEIGHT = "height"
FACE = "face"
CONTROL = "control"
POSE = "pose"
REFERENCE_3D = "world/reference_face"
LIVE_3D = "world/live_face"

STATUS_COLOURS = {"ok": (40, 170, 60), "held": (230, 160, 20), "lost": (220, 40, 40)}


def add_rerun_arguments(parser: argparse.ArgumentParser, *, spec_save: bool = True) -> None:
    """One argument group picks the Rerun sinks (rerun's own examples share theirs the same way)."""
    g = parser.add_argument_group("Rerun view")
    if spec_save:
        g.add_argument("--rerun-save", metavar="PATH", help="log to a Rerun .rrd file")
    g.add_argument("--rerun-spawn", action="store_true", help="start a Rerun viewer and stream to it")
    g.add_argument("--rerun-connect", metavar="URL",
                   help="stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    g.add_argument("--rerun-serve", nargs="?", type=int, const=9090, default=None,
                   metavar="WEB_PORT",
                   help="serve a web viewer on 127.0.0.1, its page on WEB_PORT (default 9090; "
                        "URL printed on stderr)")
    g.add_argument("--rerun-port", type=int, default=9876, metavar="PORT",
                   help="port of the viewer / server that --rerun-spawn / --rerun-serve start "
                        "(default 9876)")
    g.add_argument("--rerun-memory-limit", default="1GB", metavar="SIZE",
                   help="memory the viewer / server may hold; older data is dropped (default 1GB)")
    g.add_argument("--rerun-images-every", type=int, default=1, metavar="N",
                   help="log colour and depth images every N-th frame (default every frame)")
    g.add_argument("--rerun-recording-id", metavar="ID",
                   help="share one recording between processes (tracker and controller) so "
                        "their data land on the same timeline of one viewer")


def wanted(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "rerun_save", None) or getattr(args, "rerun_spawn", False)
                or getattr(args, "rerun_connect", None) or getattr(args, "rerun_serve", None) is not None)


def check_args(args: argparse.Namespace) -> None:
    if getattr(args, "rerun_images_every", 1) < 1:
        raise InputError(f"--rerun-images-every must be >= 1, got {args.rerun_images_every}")
    serve = getattr(args, "rerun_serve", None)
    if getattr(args, "rerun_spawn", False) and serve is not None:
        raise InputError("--rerun-spawn and --rerun-serve both start a viewer: pick one")
    if not 1 <= getattr(args, "rerun_port", 9876) <= 65535:
        raise InputError(f"--rerun-port {args.rerun_port} is outside 1..65535")
    if serve is not None and not 1 <= serve <= 65535:
        raise InputError(f"--rerun-serve {serve}: the web port is outside 1..65535")
    if serve is not None and serve == getattr(args, "rerun_port", 9876):
        raise InputError(f"--rerun-serve {serve} and --rerun-port {args.rerun_port}: "
                         f"the web page and the data server need two ports")
    save = getattr(args, "rerun_save", None)
    if save and not save.endswith(".rrd"):
        raise InputError(f"--rerun-save {save}: a Rerun file's name must end in .rrd")
    check_outputs({"--rerun-save": save})
    connect = getattr(args, "rerun_connect", None)
    if connect is not None:
        # The SDK's own judgement (its URL forms change between versions), before anything
        # runs: it refused a bad one only when the run began, with a traceback.
        import rerun as rr
        try:
            rr.GrpcSink(connect)
        except Exception as exc:   # the SDK raises plain RuntimeError / ValueError
            why = " ".join(str(exc).split())   # one line
            raise InputError(f"--rerun-connect {connect}: not a viewer's URL ({why})") from None


def blueprint():
    """Head, numbers and plots at once: images on the left, the 3D nose and plots on the right."""
    import rerun.blueprint as rrb
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="colour + face", origin=CAMERA,
                                  contents=["$origin/rgb", "$origin/face", "$origin/nose",
                                            "$origin/tip"]),
                rrb.Spatial2DView(name="depth + candidates", origin=CAMERA,
                                  contents=["$origin/depth", "$origin/face", "$origin/nose",
                                            "$origin/tip", "$origin/candidates"]),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="head height, mm", origin=HEIGHT),
                rrb.TimeSeriesView(name="face score (0..1)", origin=FACE),
                rrb.TimeSeriesView(name="head pose, mm and deg", origin=POSE),
                rrb.TimeSeriesView(name="controller", origin=CONTROL),
                rrb.Horizontal(
                    rrb.Spatial3DView(name="nose region, camera frame (mm)", origin="world"),
                    rrb.TextLogView(name="events", origin="/"),
                ),
            ),
            column_shares=[1, 1],
        ),
        collapse_panels=True,
    )


@dataclass
class _Sinks:
    save: str | None
    spawn: bool
    connect: str | None
    serve: int | None      # the web viewer's port, None: no web viewer
    memory_limit: str
    port: int = 9876


def rerun_executable() -> str:
    """The `rerun` binary that ships in the rerun-sdk wheel (package rerun_cli)."""
    import os
    import shutil
    try:
        import rerun_cli
        path = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
        if os.path.exists(path):
            return path
    except ImportError:
        pass
    found = shutil.which("rerun")
    if not found:
        raise InputError("the Rerun viewer is not installed (pip install rerun-sdk)")
    return found


def start_viewer(extra: list[str], port: int, timeout_s: float = 10.0):
    """Start `rerun` bound to 127.0.0.1 (the SDK's own spawn and serve listen on every
    interface: patient images must not be offered to the network) and wait until it listens."""
    import socket
    import subprocess
    import time
    cmd = [rerun_executable(), "--bind", "127.0.0.1", "--port", str(port), *extra]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise InputError(f"the Rerun viewer stopped at once (exit {proc.returncode}); is port "
                             f"{port} free, and for --rerun-spawn is there a display?")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc
        except OSError:
            time.sleep(0.1)
    proc.terminate()
    raise InputError(f"the Rerun viewer did not listen on 127.0.0.1:{port} within {timeout_s:g} s")


class RerunLog:
    """A Rerun recording stream with the sinks the options asked for.

    Logging runs in the frame loop: images can be thinned (`images_every`) and the viewer's
    memory is capped, so a long run neither slows the 30 Hz loop nor grows without bound.
    """

    def __init__(self, sinks: _Sinks, images_every: int = 1, application: str = "tracker",
                 recording_id: str | None = None):
        import rerun as rr
        self.rr = rr
        self.images_every = images_every
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id, send_properties=False)
        self.viewer = None
        self._serve = sinks.serve is not None  # a served viewer is ours to stop; a spawned window is the user's
        targets = []
        if sinks.save:
            targets.append(rr.FileSink(sinks.save))
        if sinks.connect:
            targets.append(rr.GrpcSink(sinks.connect))
        local = f"rerun+http://127.0.0.1:{sinks.port}/proxy"
        # The viewer and the server drop the oldest data beyond their limit: memory is bounded.
        if sinks.spawn:
            self.viewer = start_viewer(["--memory-limit", sinks.memory_limit], sinks.port)
            targets.append(rr.GrpcSink(local))
        elif sinks.serve is not None:
            self.viewer = start_viewer(["--serve-web", "--web-viewer-port", str(sinks.serve),
                                        "--server-memory-limit", sinks.memory_limit], sinks.port)
            targets.append(rr.GrpcSink(local))
            print(f"{application}: Rerun web viewer on http://127.0.0.1:{sinks.serve} "
                  f"(data at {local})", file=sys.stderr, flush=True)
        if targets:
            self.rec.set_sinks(*targets, default_blueprint=blueprint())
        self._t_kind: str | None = None
        self._last_status: str | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace, application: str = "tracker") -> "RerunLog":
        check_args(args)
        return cls(_Sinks(getattr(args, "rerun_save", None), getattr(args, "rerun_spawn", False),
                          getattr(args, "rerun_connect", None), getattr(args, "rerun_serve", None),
                          getattr(args, "rerun_memory_limit", "1GB"),
                          getattr(args, "rerun_port", 9876)),
                   getattr(args, "rerun_images_every", 1), application,
                   getattr(args, "rerun_recording_id", None))

    # -- time ------------------------------------------------------------------------------
    def set_time(self, t_s: float, seq: int | None = None) -> None:
        """Capture time on one timeline for every process: epoch seconds as timestamps,
        a recording's own clock as durations (chosen once from the first value)."""
        if self._t_kind is None:
            self._t_kind = "timestamp" if t_s > 1e9 else "duration"
        if self._t_kind == "timestamp":
            self.rec.set_time("capture_time", timestamp=t_s)
        else:
            self.rec.set_time("capture_time", duration=t_s)
        if seq is not None:
            self.rec.set_time("frame", sequence=seq)

    # -- the tracker -----------------------------------------------------------------------
    def log_camera(self, intrinsics, table_plane: np.ndarray | None, description: str) -> None:
        """The pinhole (static), so depth and colour line up with the 3D nose points."""
        rr, k = self.rr, intrinsics
        self._k = k
        self.rec.log(CAMERA, rr.Pinhole(focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy],
                                        width=k.width, height=k.height,
                                        camera_xyz=rr.ViewCoordinates.RDF,
                                        image_plane_distance=300.0), static=True)
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        for name, colour in STATUS_COLOURS.items():
            self.rec.log(f"{HEIGHT}/{name}", rr.SeriesPoints(colors=[colour], names=[name],
                                                             marker_sizes=[2.0]), static=True)
        self.rec.log(f"{HEIGHT}/truth", rr.SeriesLines(colors=[(30, 30, 30)], names=["true"]),
                     static=True)
        text = f"source: {description}"
        if table_plane is not None:
            text += f"; table plane {np.round(table_plane, 5).tolist()}"
        self.rec.log("events", rr.TextLog(text, level="INFO"), static=True)

    def log_frame(self, frame, reading, debug) -> None:
        rr = self.rr
        self.set_time(frame.t_s, reading.seq)
        if reading.seq % self.images_every == 0:
            self.rec.log(f"{CAMERA}/depth", rr.DepthImage(frame.depth_mm, meter=1000.0))
            if frame.rgb is not None:
                self.rec.log(f"{CAMERA}/rgb", rr.Image(frame.rgb, color_model="RGB"))
        colour = STATUS_COLOURS[reading.status]
        score = getattr(debug, "face_score", None)
        if debug.roi_box is not None:
            x, y, w, h = debug.roi_box
            label = reading.status if score is None else f"{reading.status}, face {score:.2f}"
            self.rec.log(f"{CAMERA}/face", rr.Boxes2D(mins=[[x, y]], sizes=[[w, h]],
                                                      colors=[colour], labels=[label]))
        else:
            self.rec.log(f"{CAMERA}/face", rr.Clear(recursive=False))
        if debug.tip_uv is not None:
            self.rec.log(f"{CAMERA}/tip", rr.Points2D([debug.tip_uv], radii=[3.0],
                                                      colors=[colour]))
        else:
            self.rec.log(f"{CAMERA}/tip", rr.Clear(recursive=False))
        cands = getattr(debug, "candidates", None) or []
        if debug.acquired:
            # What a whole-frame search weighed: every candidate tip and its face score.
            if cands:
                self.rec.log(f"{CAMERA}/candidates", rr.Points2D(
                    [[c.u, c.v] for c in cands], radii=[4.0],
                    colors=[(40, 170, 60) if c.fit.accepted else (220, 40, 40) for c in cands],
                    labels=[f"{c.fit.score:.2f}" for c in cands]))
            else:
                self.rec.log(f"{CAMERA}/candidates", rr.Clear(recursive=False))
        if score is not None and np.isfinite(score):
            self.rec.log(f"{FACE}/score", rr.Scalars([score]))
        region = debug.region
        if region is not None:
            vs, us = np.nonzero(region.mask)
            us = us + region.cols.start
            vs = vs + region.rows.start
            self.rec.log(f"{CAMERA}/nose", rr.Points2D(np.column_stack([us, vs]), radii=[0.5],
                                                       colors=[(255, 0, 255)]))
            z = frame.depth_mm[vs, us].astype(np.float64)
            k = self._k
            pts = np.column_stack([(us - k.cx) * z / k.fx, (vs - k.cy) * z / k.fy, z])
            self.rec.log(NOSE_3D, rr.Points3D(pts, radii=[0.6], colors=[(255, 0, 255)]))
        else:
            self.rec.log(f"{CAMERA}/nose", rr.Clear(recursive=False))
            self.rec.log(NOSE_3D, rr.Clear(recursive=False))
        if reading.height_mm is not None:
            self.rec.log(f"{HEIGHT}/{reading.status}", rr.Scalars([reading.height_mm]))
        if np.isfinite(frame.truth_height_mm):
            self.rec.log(f"{HEIGHT}/truth", rr.Scalars([frame.truth_height_mm]))
        # One event per change between ok and not ok (held or lost), not one per frame.
        if self._last_status is not None and (reading.status == "ok") != (self._last_status == "ok"):
            self.rec.log("events", rr.TextLog(f"frame {reading.seq}: {reading.status}",
                                              level="WARN" if reading.status != "ok" else "INFO"))
        self._last_status = reading.status

    # -- the head pose -----------------------------------------------------------------------
    def log_reference(self, surface, t_s: float, seq: int) -> None:
        """The reference face (camera frame, mm), grey; logged again when a new one is taken."""
        rr = self.rr
        self.set_time(t_s, seq)
        z = surface.depth_mm
        vs, us = np.nonzero(np.isfinite(z))
        vs, us = vs[::3], us[::3]
        zz = z[vs, us].astype(np.float64)
        k = surface.k
        pts = np.column_stack([(us - k.cx) * zz / k.fx, (vs - k.cy) * zz / k.fy, zz])
        self.rec.log(REFERENCE_3D, rr.Points3D(pts, radii=[0.5], colors=[(150, 150, 150)]))
        self.rec.log("events", rr.TextLog(f"frame {seq}: new reference ({surface.n_face_px} face "
                                          f"pixels)", level="INFO"))

    def log_pose(self, pose, fit) -> None:
        """The six pose series, and the live face points (camera frame) coloured by their
        residual against the reference: green 0, red 3 sigma of a good fit or more, grey
        unmatched."""
        rr = self.rr
        self.set_time(pose.t_s, pose.seq)
        for name, v in zip(("tx_mm", "ty_mm", "tz_mm", "roll_deg", "pitch_deg", "yaw_deg"), pose.values()):
            if v is not None:
                self.rec.log(f"{POSE}/{name}", rr.Scalars([v]))
        if fit is None or fit.points_mm is None:
            self.rec.log(LIVE_3D, rr.Clear(recursive=False))
            return
        res = np.abs(fit.residual_mm)
        scale = 3.0 * max(float(fit.sigma_mm), 0.3) if np.isfinite(fit.sigma_mm) else 3.0
        a = np.clip(np.nan_to_num(res, nan=0.0) / scale, 0.0, 1.0)
        colours = np.column_stack([255 * a, 200 * (1 - a), 40 * np.ones_like(a)]).astype(np.uint8)
        colours[~np.isfinite(res)] = (110, 110, 110)
        self.rec.log(LIVE_3D, rr.Points3D(fit.points_mm, radii=[0.6], colors=colours))

    # -- the controller ----------------------------------------------------------------------
    def log_control(self, t_s: float | None, *, setpoint_mm: float | None = None,
                    measured_mm: float | None = None, valve_u: float | None = None,
                    twin_height_mm: float | None = None, fault: str | None = None) -> None:
        rr = self.rr
        if t_s is not None:
            self.set_time(t_s)
        for name, v in (("setpoint_mm", setpoint_mm), ("filtered_mm", measured_mm),
                        ("valve_u", valve_u), ("twin_height_mm", twin_height_mm)):
            if v is not None and np.isfinite(v):
                self.rec.log(f"{CONTROL}/{name}", rr.Scalars([v]))
        if fault:
            self.rec.log("events", rr.TextLog(fault, level="WARN"))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        if self.viewer is not None and getattr(self, "_serve", False):
            self.viewer.terminate()

    def __enter__(self) -> "RerunLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
