"""The ingest's demo life cycle without DDS (``vivla_ros.core.ingest_session``): events in publication order or not,
a fake monotonic clock, and a decode that reads (rgb, stamp) tuples."""

from __future__ import annotations

import numpy as np
import pytest

from vivla_ros.core.demo_processing import DemoConfig
from vivla_ros.core.ingest_queue import EventQueue
from vivla_ros.core.ingest_session import DemoSessions, UndecodableFrame

MS = 1_000_000


class Rig:
    """A DemoSessions with every output recorded."""

    def __init__(self, **settings):
        self.t = 1000.0
        self.settings = {"require_start": False, "end_gap_s": 2.0, "end_settle_s": 0.2, **settings}
        self.statuses: list[dict] = []
        self.jobs: list[dict] = []
        self.clears = 0
        self.queue = EventQueue(64)
        self.config = DemoConfig(fps=10.0, height=32, width=32, min_frames=2)
        self.s = DemoSessions(
            queue=self.queue,
            setting=self.settings.__getitem__,
            assembly_config=lambda: self.config,
            process_config=lambda c: c,
            decode=self.decode,
            status=self.status,
            submit=self.jobs.append,
            on_clear=self.clear,
            now=lambda: self.t,
        )

    @staticmethod
    def decode(kind, msg, side):
        if msg is None:
            raise UndecodableFrame("encoding 'yuv422' is not supported")
        return msg

    def status(self, event, reason="", **fields):
        self.statuses.append({"event": event, "reason": reason, **fields})

    def clear(self):
        self.clears += 1

    def events(self):
        return [s["event"] for s in self.statuses]

    def frame(self, k: int, src: int, *, stamp: int | None = None, msg=...):
        rgb = np.full((32, 32, 3), k % 250, np.uint8)
        if msg is ...:
            msg = (rgb, 10**9 + k * 100 * MS if stamp is None else stamp)
        self.s.note_frame_arrival(self.t)
        self.s.handle("frame", ("raw", msg, 5 * 10**9, src))

    def control(self, text: str, src: int):
        self.s.handle("control", (text, src))

    def settle(self, dt: float):
        self.t += dt
        self.s.check_end()


def test_start_frames_end_gives_one_accepted_demo_after_the_settle_time():
    r = Rig()
    r.control("start", src=100)
    for k in range(5):
        r.frame(k, src=200 + k)
    r.control("end", src=300)
    r.settle(0.1)
    assert not r.jobs  # still settling: late frames may join
    r.settle(0.15)
    assert r.events() == ["started", "accepted"]
    assert len(r.jobs) == 1 and r.jobs[0]["raw"].n_input_frames == 5 and r.jobs[0]["session"] == 1
    assert r.statuses[0]["opened_by_start"] is True


def test_frames_handled_after_end_but_published_before_it_still_join_their_demo():
    r = Rig()
    r.control("start", src=100)
    r.frame(0, src=200)
    r.control("end", src=300)  # handled before the frames published at 210 and 220
    r.frame(1, src=210)
    r.frame(2, src=220)
    r.frame(3, src=400)  # published after 'end': a new demo, not this one
    r.settle(0.3)
    accepted = [s for s in r.statuses if s["event"] == "accepted"]
    assert accepted[0]["n_input_frames"] == 3 and accepted[0]["session"] == 1
    assert [s["session"] for s in r.statuses if s["event"] == "started"] == [1, 2]


def test_start_handled_after_the_first_frames_keeps_them():
    r = Rig()
    r.frame(0, src=200)  # no 'start' yet: an implicit demo begins
    r.frame(1, src=210)
    r.control("start", src=150)  # published before both frames
    assert r.statuses[-1]["reason"] == "'start' joined 2 frame(s) handled before it"
    r.frame(2, src=220)
    r.control("end", src=300)
    r.settle(0.3)
    assert r.jobs[0]["raw"].n_input_frames == 3 and r.s.session == 1


def test_a_start_after_frames_restarts_and_drops_frames_published_before_it():
    r = Rig()
    r.frame(0, src=200)
    r.frame(1, src=210)
    r.control("start", src=250)
    r.frame(2, src=240)  # of the discarded demo: ignored
    assert r.s.late_frames == 1
    assert "restarted" in r.events() and r.s.session == 2


def test_require_start_refuses_frames_outside_a_demo():
    r = Rig(require_start=True)
    r.frame(0, src=200)
    assert r.events() == ["frame_refused"] and "require_start is true" in r.statuses[0]["reason"]
    assert r.s.assembler is None


def test_a_gap_without_frames_ends_the_demo():
    r = Rig(end_gap_s=1.0)
    for k in range(3):
        r.frame(k, src=200 + k)
    r.settle(0.5)
    assert not r.jobs
    r.settle(0.6)
    assert r.statuses[-1]["event"] == "accepted" and r.statuses[-1]["reason"] == "ended by no frames for end_gap_s=1 s"


def test_an_undecodable_frame_is_refused_and_counted_and_the_demo_goes_on():
    r = Rig()
    r.control("start", src=100)
    r.frame(0, src=200)
    r.frame(1, src=210, msg=None)
    r.frame(2, src=220)
    r.control("end", src=300)
    r.settle(0.3)
    refused = [s for s in r.statuses if s["event"] == "frame_refused"]
    assert refused[0]["reason"] == "encoding 'yuv422' is not supported" and refused[0]["n_refused_frames"] == 1
    assert r.jobs[0]["raw"].n_refused_frames == 1 and r.jobs[0]["raw"].n_input_frames == 3


def test_a_refused_demo_discards_the_rest_of_its_video_until_end():
    r = Rig()
    r.config = DemoConfig(fps=10.0, height=32, width=32, min_frames=2, overflow="refuse", max_frames=3)
    r.control("start", src=100)
    for k in range(6):
        r.frame(k, src=200 + k)
    assert "refused" in r.events() and r.s.discarding
    assert r.s.late_frames == 2  # frames 4 and 5 came after the refusal
    n_before = len(r.statuses)
    r.frame(9, src=300)
    assert len(r.statuses) == n_before and r.s.late_frames == 3  # ignored, silently
    r.control("end", src=400)
    assert r.statuses[-1] == {"event": "ended", "reason": "end of a refused demo"}
    r.frame(10, src=500)  # the next video starts a new demo
    assert r.statuses[-1]["event"] == "started" and r.s.session == 2


def test_clear_discards_the_demo_and_tells_the_node():
    r = Rig()
    r.control("start", src=100)
    r.frame(0, src=200)
    r.control("clear", src=300)
    r.frame(1, src=250)  # published before 'clear'
    r.settle(5.0)
    assert r.clears == 1 and not r.jobs and r.s.late_frames == 1


@pytest.mark.parametrize(
    "text,reason",
    [
        ("jump", "unknown control 'jump' (accepted: start, end, clear)"),
        ("x" * 100, "unknown control '" + "x" * 64 + "...' (accepted: start, end, clear)"),
        ("end", "'end' without a demo in progress"),
    ],
)
def test_bad_controls_are_refused_with_the_reason(text, reason):
    r = Rig()
    r.control(text, src=100)
    assert r.statuses == [{"event": "control_refused", "reason": reason}]


def test_controls_are_case_and_space_insensitive():
    r = Rig()
    r.control("  START\n", src=100)
    assert r.events() == ["started"]


def test_a_second_end_finishes_the_demo_still_settling():
    r = Rig()
    r.control("start", src=100)
    r.frame(0, src=110)
    r.frame(1, src=120)
    r.control("end", src=200)
    r.control("start", src=300)
    r.frame(2, src=310)
    r.frame(3, src=320)
    r.control("end", src=400)  # the first demo is finalised now, before the second starts settling
    assert len(r.jobs) == 1 and r.jobs[0]["session"] == 1
    r.settle(0.3)
    assert [j["session"] for j in r.jobs] == [1, 2]
