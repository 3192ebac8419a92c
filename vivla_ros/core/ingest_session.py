"""The ingest node's demo life cycle, ROS-free: which frames belong to which demo, when a demo starts and ends.

DDS does not order messages across topics, and the executor takes one message per subscription at a time, so
``end`` can be handled before the last frames and ``start`` after the first ones. Frames and control are therefore
ordered by their *publication* time (the DDS source timestamp, ``src``, ns): a frame belongs to the demo whose
``start`` was published before it and whose ``end`` after it; frames handled up to ``end_settle_s`` after ``end``
still join their demo. Without ``start`` the first frame begins a demo (unless ``require_start``); a gap of
``end_gap_s`` without frames ends it; ``clear`` discards it.

``DemoSessions`` is driven by the node's assembler thread (``handle`` for each queued event, ``check_end`` after
each), and by the subscription callbacks only through ``note_frame_arrival``. What it decides goes out through
callables the node gives it: ``status`` (``/demo/status`` events), ``submit`` (an accepted demo, to the processing
thread), ``on_clear`` (publish the empty demo). ``decode`` turns a message into RGB (the node's image conversion);
it raises ``UndecodableFrame`` for a frame it cannot read.

State (touched by the assembler thread only):
    assembler   the demo receiving frames (None: no demo in progress); start_src its 'start'
    closing     (assembler, end_src, deadline, start_src): a demo after its 'end'; frames published between its start
                and end_src still go to it until the deadline (handled time of 'end' + end_settle_s), then it is
                finalised
    floor_src   frames published before this belong to an earlier (ended or restarted) demo: ignored
    discarding  the demo in progress was refused: its frames are ignored until end/start/clear/gap
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from vivla_ros import constants as C
from vivla_ros.core.demo_processing import DemoAssembler, DemoConfig, DemoRefused, FrameRefused
from vivla_ros.core.ingest_queue import EventQueue

CONTROL_COMMANDS = ("start", "end", "clear")


class UndecodableFrame(ValueError):
    """``decode`` could not read a frame (bad encoding, size, payload): the frame is refused, the demo goes on."""


class DemoSessions:
    """The demo life cycle of the ingest's topics (see the module docstring)."""

    def __init__(
        self,
        *,
        queue: EventQueue,
        setting: Callable[[str], Any],
        assembly_config: Callable[[], DemoConfig],
        process_config: Callable[[DemoConfig], DemoConfig],
        decode: Callable[[str, Any, int], tuple[np.ndarray, int]],
        status: Callable[..., None],
        submit: Callable[[dict], None],
        on_clear: Callable[[], None],
        now: Callable[[], float] = time.monotonic,
    ):
        """``setting(name)``: the current value of ``require_start``, ``end_gap_s`` or ``end_settle_s``.
        ``assembly_config()``: the config a new demo is assembled at; ``process_config(asm_config)``: the config its
        accepted frames are processed at. ``decode(kind, msg, max_side)`` -> (RGB uint8 [H, W, 3], header stamp ns
        or 0). ``status(event, reason, **fields)``; ``submit(job)``; ``on_clear()``; ``now()``: monotonic s."""
        self._queue = queue
        self._setting = setting
        self._assembly_config = assembly_config
        self._process_config = process_config
        self._decode = decode
        self._status = status
        self._submit = submit
        self._on_clear = on_clear
        self._now = now
        self.assembler: DemoAssembler | None = None
        self.discarding = False
        self.closing: tuple[DemoAssembler, int, float, int] | None = None
        self.start_src = 0
        self.implicit = False
        self.floor_src = 0
        self.late_frames = 0  #: frames of earlier demos handled after their end (ignored)
        self.last_frame_t = 0.0
        self.dropped_in_demo = 0
        self.session = 0  #: number of the newest demo (its statuses carry it as ``session``)

    # ------------------------------------------------------------------ inputs
    def note_frame_arrival(self, t: float | None = None) -> None:
        """A frame arrived (subscription callback, before it is queued): the end gap counts from here."""
        self.last_frame_t = self._now() if t is None else t

    def handle(self, kind: str, payload: tuple) -> None:
        """One queued event: ``("frame", (msg_kind, msg, recv_ns, src))`` or ``("control", (text, src))``."""
        if kind == "frame":
            self.handle_frame(*payload)
        else:
            self.handle_control(*payload)

    def handle_frame(self, kind: str, msg, recv_ns: int, src: int) -> None:
        dropped = self._queue.take_dropped()
        if self.closing is not None and self.closing[3] <= src < self.closing[1]:
            asm = self.closing[0]
        elif src < self.floor_src or self.discarding:
            self.late_frames += 1
            return  # a frame of an earlier demo (published before its 'end' / the next 'start'), or refused
        else:
            if self.assembler is None:
                if self._setting("require_start"):
                    self._status(
                        "frame_refused",
                        f"frame outside a demo: send 'start' on {C.TOPIC_DEMO_CONTROL} first (require_start is true)",
                    )
                    return
                self._new_demo(src, explicit=False)
            asm = self.assembler
        self.dropped_in_demo += dropped
        side = asm.config.max_image_side
        try:
            rgb, stamp = self._decode(kind, msg, side)
            asm.add_frame(rgb, stamp if stamp > 0 else recv_ns)
        except (UndecodableFrame, FrameRefused) as exc:
            if isinstance(exc, UndecodableFrame):
                asm.note_refused(str(exc))
            self._status(
                "frame_refused",
                str(exc),
                topic=C.TOPIC_DEMO_VIDEO if kind == "raw" else C.TOPIC_DEMO_VIDEO_COMPRESSED,
                n_input_frames=asm.n_input,
                n_refused_frames=asm.n_refused,
            )
        except DemoRefused as exc:
            self._refuse_current(asm, exc.reason)

    def handle_control(self, data: str, src: int) -> None:
        cmd = str(data).strip().lower()
        if cmd not in CONTROL_COMMANDS:
            shown = repr(data if len(data) <= 64 else data[:64] + "...")
            self._status("control_refused", f"unknown control {shown} (accepted: {', '.join(CONTROL_COMMANDS)})")
            return
        if cmd == "start":
            asm = self.assembler
            if asm is not None and self.implicit and self.start_src >= src:
                # its frames were published after this 'start' but handled before it: they are this demo's
                self.implicit = False
                self.start_src = src
                self._status(
                    "started",
                    f"'start' joined {asm.n_input} frame(s) handled before it",
                    source="topic",
                    session=asm.session,
                    opened_by_start=True,
                )
                return
            if asm is not None and not asm.empty:
                self._status("restarted", f"'start' discarded a demo in progress ({asm.n_input} frames)")
            self.floor_src = max(self.floor_src, src)
            self._new_demo(src, explicit=True)
        elif cmd == "end":
            if self.assembler is not None:
                if self.closing is not None:  # an earlier demo still settling: finish it now
                    self._finalize(self.closing[0], "end")
                self.closing = (self.assembler, src, self._now() + float(self._setting("end_settle_s")), self.start_src)
                self.assembler = None
                self.floor_src = max(self.floor_src, src)
            elif self.discarding:
                self.discarding = False
                self.floor_src = max(self.floor_src, src)
                self._status("ended", "end of a refused demo")
            else:
                self._status("control_refused", "'end' without a demo in progress")
        else:  # clear
            self.assembler = None
            self.closing = None
            self.discarding = False
            self.floor_src = max(self.floor_src, src)
            self._on_clear()

    def check_end(self) -> None:
        """End a demo whose settle time after 'end' is over, or whose frames stopped for ``end_gap_s``."""
        now = self._now()
        if self.closing is not None and now >= self.closing[2] and len(self._queue) == 0:
            asm = self.closing[0]
            self.closing = None
            self._finalize(asm, "end")
        gap = float(self._setting("end_gap_s"))
        if gap > 0 and now - self.last_frame_t > gap and len(self._queue) == 0:
            if self.assembler is not None and not self.assembler.empty:
                asm, self.assembler = self.assembler, None
                self._finalize(asm, f"no frames for end_gap_s={gap:g} s")
            elif self.discarding:
                self.discarding = False

    # ------------------------------------------------------------------ transitions
    def _new_demo(self, src: int, explicit: bool) -> None:
        self.session += 1  # echoed by every status of this demo: whose verdict is whose
        self.assembler = DemoAssembler(self._assembly_config(), source="topic", session=self.session)
        self.start_src = src
        self.implicit = not explicit
        self.discarding = False
        self._queue.take_dropped()
        self.dropped_in_demo = 0
        self._status(
            "started",
            "" if explicit else "first frame without 'start'",
            source="topic",
            session=self.session,
            opened_by_start=explicit,
        )

    def _refuse_current(self, asm: DemoAssembler, reason: str) -> None:
        self._status(
            "refused",
            reason,
            source="topic",
            n_input_frames=asm.n_input,
            n_refused_frames=asm.n_refused,
            session=asm.session,
        )
        if self.closing is not None and self.closing[0] is asm:
            self.closing = None  # its 'end' came already: floor_src drops the rest
            self._status("ended", "end of a refused demo")
        else:
            self.assembler = None
            self.discarding = True  # the rest of this video is ignored until end/start/clear/gap

    def _finalize(self, asm: DemoAssembler, why: str) -> None:
        dropped = self.dropped_in_demo + self._queue.take_dropped()
        try:
            raw = asm.finish()
        except DemoRefused as exc:
            self._status("refused", exc.reason, source="topic", ended_by=why, session=asm.session)
            return
        self._status(
            "accepted",
            f"ended by {why}",
            source="topic",
            session=asm.session,
            n_input_frames=raw.n_input_frames,
            n_held_frames=int(raw.frames.shape[0]),
            n_refused_frames=raw.n_refused_frames,
            n_dropped_frames=dropped,
            keep_every=raw.keep_every,
        )
        self._submit(
            {
                "kind": "raw",
                "raw": raw,
                "config": self._process_config(asm.config),
                "dropped": dropped,
                "session": asm.session,
            }
        )
