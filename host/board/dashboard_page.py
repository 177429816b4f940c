"""The dashboard's Bokeh page and server (host/board/dashboard.py has the board side).

One page per browser tab: a streaming ColumnDataSource (``name="telemetry"``) fed every
`dashboard.REFRESH_MS` with every row since the last update, plots that scroll over the last
``window_s``, the status panel and the controls.  The page's JavaScript is Bokeh's own, served
by this server from the installed package (``resources="server"``), never from a CDN.  A
`CustomJS` on the source's stream records, in the browser, how old each newest point is when
the next animation frame draws it (``window.__live_latency_ms``, for bench/bench_live.py).
"""

from __future__ import annotations

import socket

from bokeh.application import Application
from bokeh.application.handlers.function import FunctionHandler
from bokeh.document import Document
from bokeh.layouts import column, row
from bokeh.models import Button, ColumnDataSource, CustomJS, Div, NumericInput, TextInput
from bokeh.plotting import figure
from bokeh.server.server import Server

from host.board import dashboard
from host.errors import HostError

LATENCY_JS = """
const rx = source.data.rx_ms;
if (rx.length) {
  const newest = rx[rx.length - 1];
  requestAnimationFrame(() => {
    const lat = (window.__live_latency_ms = window.__live_latency_ms || []);
    lat.push(Date.now() - newest);
    if (lat.length > 10000) lat.shift();
  });
}
"""


def make_document(session: dashboard.Session, window_s: float, out_dir: str):
    """The page builder Bokeh calls for each new browser tab."""
    rollover = int(window_s * session.info.rate_hz)

    def build(doc: Document) -> None:
        source = ColumnDataSource({c: [] for c in dashboard.COLUMNS}, name="telemetry")
        source.js_on_change("streaming", CustomJS(args={"source": source}, code=LATENCY_JS))
        speed = figure(title="speed (rpm)", height=260, sizing_mode="stretch_width",
                       x_axis_label="board time (s)", name="speed")
        speed.x_range.follow, speed.x_range.follow_interval = "end", window_s
        speed.line("t", "sp", source=source, color="gray", legend_label="setpoint")
        speed.line("t", "rpm", source=source, color="navy", legend_label="measured")
        predicted = ColumnDataSource({"t": [], "rpm": []}, name="prediction")
        if session.model is not None:
            speed.line("t", "rpm", source=predicted, color="darkorange", line_dash="dashed",
                       legend_label="predicted")
        speed.legend.location = "top_left"
        duty = figure(title="duty", height=200, sizing_mode="stretch_width",
                      x_range=speed.x_range, name="duty")
        duty.line("t", "duty", source=source, color="firebrick", legend_label="duty")
        if session.extended:
            for col, color in (("p", "green"), ("i", "orange"), ("d", "purple")):
                duty.line("t", col, source=source, color=color, legend_label=col.upper())
        duty.legend.location = "top_left"
        status = Div(text="status: ...", name="status", sizing_mode="stretch_width")
        said = Div(text="", name="said", sizing_mode="stretch_width")
        rpm_in = NumericInput(value=100, low=0, title="hold rpm", name="hold_rpm", width=110)
        step_in = NumericInput(value=150, low=0, title="step to rpm", name="step_rpm", width=110)
        step_s = NumericInput(value=3, low=0.1, mode="float", title="for s", name="step_s",
                              width=80)
        trial_in = NumericInput(value=10, title="trial step rpm", name="trial_step", width=110)
        path_in = TextInput(value=f"{out_dir}/dashboard.csv", title="run log",
                            name="record_path", width=220)
        buttons = {name: Button(label=label, name=name, width=110) for name, label in (
            ("hold", "hold speed"), ("step", "step"), ("stop", "stop"),
            ("clear", "clear faults"), ("backup", "backup"), ("record", "record"),
            ("trial", "trial gains"))}
        buttons["stop"].button_type = "danger"
        count = [0]
        shown: list = [None]  # the prediction on the page
        told: list = [session.trial_outcome]  # the trial outcome the page has said

        def act(name, fn) -> None:
            def handler() -> None:
                try:
                    said.text = fn()
                except HostError as exc:
                    said.text = f"host: {exc}"
            buttons[name].on_click(handler)

        def record() -> str:
            if buttons["record"].label == "record":
                text = session.start_recording(path_in.value)
                buttons["record"].label = "stop recording"
                return text
            buttons["record"].label = "record"
            return session.stop_recording()

        act("hold", lambda: session.hold(float(rpm_in.value or 0)))
        act("step", lambda: session.step(float(step_in.value or 0), float(step_s.value or 0)))
        act("stop", session.stop)
        act("clear", session.clear_faults)
        act("backup", lambda: session.backup(f"{out_dir}/board-backup.json"))
        act("record", record)
        act("trial", lambda: session.start_trial(float(rpm_in.value or 0),
                                                 float(trial_in.value or 0),
                                                 float(step_s.value or 0),
                                                 f"{out_dir}/trial.csv"))
        buttons["trial"].disabled = session.gains is None or session.model is None

        def update() -> None:
            if session.prediction is not None and session.prediction[0] != shown[0]:
                shown[0] = session.prediction[0]
                predicted.data = {"t": session.prediction[0], "rpm": session.prediction[1]}
            cols, count[0] = session.rows_since(count[0])
            if cols["t"]:
                source.stream(cols, rollover=rollover)

        def show_status() -> None:
            try:
                status.text = session.status_text()
            except HostError as exc:
                status.text = f"host: {exc}"
            if session.ended:
                status.text += f" | telemetry ended: {session.ended}"
            if session.prediction_error:
                said.text, session.prediction_error = f"host: {session.prediction_error}", None
            running = session.trial_running()
            if not running and session.trial_outcome and session.trial_outcome != told[0]:
                told[0] = said.text = session.trial_outcome
            buttons["trial"].label = "trial running" if running else "trial gains"

        doc.add_periodic_callback(update, dashboard.REFRESH_MS)
        doc.add_periodic_callback(show_status, dashboard.STATUS_MS)
        wrap = {"flex-wrap": "wrap", "row-gap": "6px"}  # a phone-width screen: rows wrap
        controls = column(
            row(rpm_in, buttons["hold"], step_in, step_s, buttons["step"],
                sizing_mode="stretch_width", styles=wrap),
            row(buttons["stop"], buttons["clear"], buttons["backup"], path_in,
                buttons["record"], sizing_mode="stretch_width", styles=wrap),
            row(trial_in, buttons["trial"], sizing_mode="stretch_width", styles=wrap),
            said, sizing_mode="stretch_width")
        doc.add_root(column(status, speed, duty, controls, sizing_mode="stretch_width"))
        doc.title = f"ebike-tune live: {session.url}"

    return build


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(session: dashboard.Session, listen_port: int, window_s: float,
          out_dir: str) -> Server:
    """The Bokeh server for the page on 127.0.0.1 (not started: run its io_loop)."""
    port = listen_port or free_port()
    app = Application(FunctionHandler(make_document(session, window_s, out_dir)))
    try:
        return Server({"/": app}, port=port, address="127.0.0.1",
                      allow_websocket_origin=[f"127.0.0.1:{port}"], num_procs=1)
    except OSError as exc:
        raise HostError(f"cannot listen on 127.0.0.1:{port}: {exc.strerror}") from exc
