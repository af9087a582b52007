"""`--live`: a Foxglove WebSocket server (foxglove-sdk) in a process of its own.

It reads the loop's telemetry ring (`runtime.telemetry`: bounded, oldest dropped, the
loop never waits) and logs, at `rate_hz`, the newest record's values on JSON channels
and the paths as Foxglove's own schemas. `examples/foxglove_layout.json` shows them
(open Foxglove → "Open connection" → ws://127.0.0.1:8765, then import the layout):

    /ssmp/state      loop state, cycles, overruns, frames, telemetry dropped  (JSON)
    /ssmp/errors     e_x, e_y (m), e_phi (rad)                                (JSON)
    /ssmp/torques    tau1..tau4 (N·m), saturated                              (JSON)
    /ssmp/pose       x, y, phi, v, omega, and the desired ones                (JSON)
    /ssmp/path       the desired and the driven path (foxglove.PosesInFrame)
    /tf              odom → base_link (foxglove.FrameTransform)
"""

from __future__ import annotations

import signal
import time
from collections import deque
from pathlib import Path

from ssmp_ctrl.protocol.frames import ControllerState
from ssmp_ctrl.runtime.telemetry import TelemetryReader

TRAIL = 2000  # poses kept of each path (every 10th cycle)


def _schema(props: dict[str, str]) -> dict:
    return {"type": "object", "properties": {k: {"type": v} for k, v in props.items()}}


CHANNELS = {
    "/ssmp/state": _schema(
        {"state": "string", "cycles": "number", "overruns": "number", "frames_in": "number",
         "frames_out": "number", "telemetry_dropped": "number", "t_s": "number"}
    ),
    "/ssmp/errors": _schema({"e_x_m": "number", "e_y_m": "number", "e_phi_rad": "number"}),
    "/ssmp/torques": _schema(
        {"tau1_Nm": "number", "tau2_Nm": "number", "tau3_Nm": "number", "tau4_Nm": "number",
         "saturated": "boolean"}
    ),
    "/ssmp/pose": _schema(
        {k: "number" for k in ("x_m", "y_m", "phi_rad", "v_mps", "omega_rad_s",
                               "x_d_m", "y_d_m", "phi_d_rad", "v_d_mps", "omega_d_rad_s")}
    ),
}  # fmt: skip


class LiveView:
    def __init__(self, telemetry: Path, host: str = "127.0.0.1", port: int = 8765):
        import foxglove
        from foxglove.channels import FrameTransformChannel, PosesInFrameChannel

        self.fox = foxglove
        self.reader = TelemetryReader(telemetry)
        self.server = foxglove.start_server(name="ssmp-ctrl", host=host, port=port)
        self.channels = {t: foxglove.Channel(t, schema=s) for t, s in CHANNELS.items()}
        self.path_channel = PosesInFrameChannel("/ssmp/path")
        self.desired_channel = PosesInFrameChannel("/ssmp/desired_path")
        self.tf_channel = FrameTransformChannel("/tf")
        self.desired: deque = deque(maxlen=TRAIL)
        self.driven: deque = deque(maxlen=TRAIL)
        self.records = 0
        self.logged = 0

    @property
    def port(self) -> int:
        return self.server.port

    def tick(self, with_paths: bool) -> None:
        records = self.reader.read_new()
        self.records += len(records)
        for rec in records:
            if round(rec["cycles"]) % 10 == 0:
                self.desired.append((rec["x_d_m"], rec["y_d_m"], rec["phi_d_rad"]))
                self.driven.append((rec["x_m"], rec["y_m"], rec["phi_rad"]))
        if records:
            self.log(records[-1], with_paths)

    def log(self, rec: dict, with_paths: bool) -> None:
        from foxglove import messages as fm

        ns = round(rec["wall_time_s"] * 1e9)
        state = ControllerState(round(rec["state"])).name
        self.channels["/ssmp/state"].log(
            {"state": state, "cycles": rec["cycles"], "overruns": rec["overruns"],
             "frames_in": rec["frames_in"], "frames_out": rec["frames_out"],
             "telemetry_dropped": self.reader.dropped, "t_s": rec["t_s"]},
            log_time=ns,
        )  # fmt: skip
        self.channels["/ssmp/errors"].log(
            {k: rec[k] for k in ("e_x_m", "e_y_m", "e_phi_rad")}, log_time=ns
        )
        torques = {f"tau{i}_Nm": rec[f"tau{i}_Nm"] for i in range(1, 5)}
        self.channels["/ssmp/torques"].log(
            {**torques, "saturated": bool(rec["saturated"])}, log_time=ns
        )
        self.channels["/ssmp/pose"].log(
            {k: rec[k] for k in CHANNELS["/ssmp/pose"]["properties"]}, log_time=ns
        )
        stamp = fm.Timestamp(ns // 10**9, ns % 10**9)
        self.tf_channel.log(
            fm.FrameTransform(
                timestamp=stamp, parent_frame_id="odom", child_frame_id="base_link",
                translation=fm.Vector3(x=rec["x_m"], y=rec["y_m"], z=0.0),
                rotation=_yaw(fm, rec["phi_rad"]),
            ),
            log_time=ns,
        )  # fmt: skip
        if with_paths:
            for channel, poses in ((self.desired_channel, self.desired),
                                   (self.path_channel, self.driven)):  # fmt: skip
                channel.log(
                    fm.PosesInFrame(
                        timestamp=stamp, frame_id="odom",
                        poses=[fm.Pose(position=fm.Vector3(x=x, y=y, z=0.0),
                                      orientation=_yaw(fm, p)) for x, y, p in poses],
                    ),
                    log_time=ns,
                )  # fmt: skip
        self.logged += 1

    def serve(self, rate_hz: float = 30.0, max_s: float | None = None) -> None:
        stopping: list[bool] = []
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stopping.append(True))
        end = None if max_s is None else time.monotonic() + max_s
        closed_at = None
        k = 0
        while not stopping and (end is None or time.monotonic() < end):
            self.tick(with_paths=k % 10 == 0)
            k += 1
            if self.reader.closed:
                closed_at = closed_at or time.monotonic()
                if time.monotonic() - closed_at > 1.0:
                    break
            time.sleep(1.0 / rate_hz)
        self.tick(with_paths=True)

    def close(self) -> None:
        self.server.stop()
        self.reader.close()


def _yaw(fm, phi: float):
    import math

    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * phi), w=math.cos(0.5 * phi))


def serve(telemetry: Path, host: str, port: int, rate_hz: float, max_s: float | None) -> dict:
    view = LiveView(telemetry, host, port)
    print(f"live-view: ws://{host}:{view.port} (Foxglove: Open connection)", flush=True)
    try:
        view.serve(rate_hz, max_s)
    finally:
        view.close()
    return {"records": view.records, "dropped": view.reader.dropped, "logged": view.logged}
