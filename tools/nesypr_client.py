#!/usr/bin/env python3
"""Python client of `nesypr serve`, on the PyPI `iceoryx2` package (0.10.0, the version of
the daemon's crate): the same `#[repr(C)]` layouts as src/ipc/payload.rs, as ctypes
structures, and the same waiting on the `<instance>/clients` event (docs/ipc.md).

As a program it is a stand-in perception process: it sends PDDL problem files (their
objects, initial facts and goal) and prints one JSON object per answer:

    python3 tools/nesypr_client.py --instance nesypr PROBLEM.pddl... [--feedback success|failure]
"""

import argparse
import ctypes
import json
import os
import sys
import time

import iceoryx2 as iox2

DOMAIN_MAX = 64
OBJECTS_MAX = 2048
INIT_MAX = 12288
GOAL_MAX = 1024
TEXT_MAX = 4096

STATUS = ["Planned", "Busy", "Malformed", "Oversized", "UnknownDomain", "Failed", "ShuttingDown"]
ACK_STATUS = ["Applied", "UnknownTask", "Failed", "Busy"]

# Event ids (src/ipc/services.rs).
REQUEST_SENT = 1
FEEDBACK_SENT = 2


class PlanRequest(ctypes.Structure):
    """nesypr::PlanRequest.v1"""

    _fields_ = [
        ("task_id", ctypes.c_uint64),
        ("domain_len", ctypes.c_uint32),
        ("objects_len", ctypes.c_uint32),
        ("init_len", ctypes.c_uint32),
        ("goal_len", ctypes.c_uint32),
        ("domain", ctypes.c_uint8 * DOMAIN_MAX),
        ("objects", ctypes.c_uint8 * OBJECTS_MAX),
        ("init", ctypes.c_uint8 * INIT_MAX),
        ("goal", ctypes.c_uint8 * GOAL_MAX),
    ]

    @staticmethod
    def type_name() -> str:
        return "nesypr::PlanRequest.v1"


class PlanResponse(ctypes.Structure):
    """nesypr::PlanResponse.v1"""

    _fields_ = [
        ("task_id", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("actions", ctypes.c_uint32),
        ("text_len", ctypes.c_uint32),
        ("tokens_in", ctypes.c_uint32),
        ("tokens_out", ctypes.c_uint32),
        ("steps_applicable", ctypes.c_uint32),
        ("goals_met", ctypes.c_uint32),
        ("goals_total", ctypes.c_uint32),
        ("goal_reached", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("queued_ns", ctypes.c_uint64),
        ("prefill_ns", ctypes.c_uint64),
        ("reconstruct_ns", ctypes.c_uint64),
        ("decode_ns", ctypes.c_uint64),
        ("handled_ns", ctypes.c_uint64),
        ("text", ctypes.c_uint8 * TEXT_MAX),
    ]

    @staticmethod
    def type_name() -> str:
        return "nesypr::PlanResponse.v1"


class Feedback(ctypes.Structure):
    """nesypr::Feedback.v1"""

    _fields_ = [
        ("task_id", ctypes.c_uint64),
        ("success", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "nesypr::Feedback.v1"


class FeedbackAck(ctypes.Structure):
    """nesypr::FeedbackAck.v1"""

    _fields_ = [
        ("task_id", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "nesypr::FeedbackAck.v1"


def sections(text: str) -> dict:
    """The `(:domain NAME)`, `:objects`, `:init` and `:goal` bodies of a PDDL problem, as
    text (`;` comments dropped). The daemon parses and checks them."""
    text = "\n".join(line.split(";", 1)[0] for line in text.splitlines())
    low = text.lower()
    out = {}
    for key in (":domain", ":objects", ":init", ":goal"):
        start = low.find("(" + key)
        if start < 0:
            out[key] = ""
            continue
        depth = 0
        for end in range(start, len(text)):
            if text[end] == "(":
                depth += 1
            elif text[end] == ")":
                depth -= 1
                if depth == 0:
                    break
        out[key] = text[start + 1 + len(key) : end].strip()
    return {
        "domain": out[":domain"],
        "objects": out[":objects"],
        "init": out[":init"],
        "goal": out[":goal"],
    }


def _put(field, text: bytes, limit: int, name: str) -> int:
    if len(text) > limit:
        raise ValueError(f"{name} is {len(text)} bytes, the limit is {limit}")
    ctypes.memmove(field, text, len(text))
    return len(text)


def look(is_connected, receive):
    """One look at a request in flight, given its `is_connected` and `receive`:
    ("answered", response), ("waiting", None) or ("gone", None). `is_connected` is read
    first: iceoryx2 disconnects a request as soon as the server drops it, which the daemon
    does right after sending the answer, so read the other way round an answer landing
    between the two reads would be taken for a vanished daemon (docs/ipc.md; the Rust
    client's `client::look`; tests/ipc_look.py drives that interleaving)."""
    connected = is_connected()
    r = receive()
    if r is not None:
        return "answered", r
    return ("waiting" if connected else "gone"), None


class Client:
    """One connection to the daemon of `instance`; use it from one thread."""

    def __init__(self, instance: str = "nesypr"):
        iox2.set_log_level(iox2.LogLevel.Error)
        self.node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)

        def name(leaf):
            return iox2.ServiceName.new(f"{instance}/{leaf}")

        self.plan_service = (
            self.node.service_builder(name("plan"))
            .request_response(PlanRequest, PlanResponse)
            .open()
        )
        self.client = self.plan_service.client_builder().create()
        fb = self.node.service_builder(name("feedback")).publish_subscribe(Feedback).open()
        self.publisher = fb.publisher_builder().create()
        ack = self.node.service_builder(name("feedback/ack")).publish_subscribe(FeedbackAck).open()
        self.acks = ack.subscriber_builder().create()
        self.daemon = self.node.service_builder(name("daemon")).event().open().notifier_builder().create()
        self.woken = self.node.service_builder(name("clients")).event().open().listener_builder().create()
        self.next_task = 0

    def new_task_id(self) -> int:
        """The process id in the high 32 bits, a counter in the low 32 (as the Rust client)."""
        self.next_task += 1
        return (os.getpid() << 32) | (self.next_task & 0xFFFFFFFF)

    def _sleep(self, deadline: float):
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("no answer from the daemon in time (is it running?)")
        self.woken.timed_wait(iox2.Duration.from_secs_f64(min(left, 0.2)))

    def plan(self, task_id: int, domain: str, objects: str, init: str, goal: str, timeout: float = 60.0) -> dict:
        """Sends one request and waits for its answer, returned as a dict."""
        req = self.client.loan_uninit()
        p = req.payload().contents
        ctypes.memset(ctypes.addressof(p), 0, ctypes.sizeof(PlanRequest))
        p.task_id = task_id
        p.domain_len = _put(p.domain, domain.encode(), DOMAIN_MAX, "domain name")
        p.objects_len = _put(p.objects, objects.encode(), OBJECTS_MAX, ":objects")
        p.init_len = _put(p.init, init.encode(), INIT_MAX, ":init")
        p.goal_len = _put(p.goal, goal.encode(), GOAL_MAX, ":goal")
        t0 = time.monotonic()
        pending = req.assume_init().send()
        self.daemon.notify_with_custom_event_id(iox2.EventId.new(REQUEST_SENT))
        deadline = t0 + timeout
        while True:
            seen, r = look(lambda: pending.is_connected, pending.receive)
            if seen == "answered":
                break
            if seen == "gone":
                raise ConnectionError("the daemon went away before answering")
            self._sleep(deadline)
        rt = time.monotonic() - t0
        c = r.payload().contents
        text = bytes(c.text[: min(c.text_len, TEXT_MAX)]).decode("utf-8", "replace")
        status = STATUS[c.status] if c.status < len(STATUS) else f"unknown({c.status})"
        return {
            "task_id": c.task_id,
            "status": status,
            "actions": text.splitlines() if status == "Planned" else [],
            "text": text,
            "tokens_in": c.tokens_in,
            "tokens_out": c.tokens_out,
            "steps_applicable": c.steps_applicable,
            "goals_met": c.goals_met,
            "goals_total": c.goals_total,
            "goal_reached": bool(c.goal_reached),
            "queued_ms": c.queued_ns / 1e6,
            "prefill_ms": c.prefill_ns / 1e6,
            "reconstruct_ms": c.reconstruct_ns / 1e6,
            "decode_ms": c.decode_ns / 1e6,
            "handled_ms": c.handled_ns / 1e6,
            "round_trip_ms": rt * 1e3,
        }

    def feedback(self, task_id: int, success: bool, timeout: float = 30.0) -> str:
        """Reports a task's outcome; returns the acknowledgement's status ("Applied": on disk)."""
        # receive() attaches the subscriber to the daemon's publisher (and drops old acks),
        # so that the acknowledgement cannot be published before we are connected.
        while self.acks.receive() is not None:
            pass
        sample = self.publisher.loan_uninit()
        f = sample.payload().contents
        f.task_id = task_id
        f.success = 1 if success else 0
        f._reserved = 0
        delivered = sample.assume_init().send()
        if delivered == 0:
            raise ConnectionError("the feedback reached no daemon")
        self.daemon.notify_with_custom_event_id(iox2.EventId.new(FEEDBACK_SENT))
        deadline = time.monotonic() + timeout
        while True:
            while True:
                s = self.acks.receive()
                if s is None:
                    break
                a = s.payload().contents
                if a.task_id == task_id:
                    return ACK_STATUS[a.status] if a.status < len(ACK_STATUS) else f"unknown({a.status})"
            self._sleep(deadline)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--instance", default="nesypr")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for each answer")
    ap.add_argument("--feedback", choices=["success", "failure"], help="report this outcome for every plan")
    ap.add_argument("problems", nargs="+")
    args = ap.parse_args()
    client = Client(args.instance)
    for path in args.problems:
        with open(path, encoding="utf-8") as f:
            s = sections(f.read())
        task_id = client.new_task_id()
        r = client.plan(task_id, s["domain"], s["objects"], s["init"], s["goal"], args.timeout)
        r["problem"] = path
        if args.feedback and r["status"] == "Planned":
            r["ack"] = client.feedback(task_id, args.feedback == "success", args.timeout)
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
