"""The Python client's one look at a request in flight (`look` in tools/nesypr_client.py),
driven as tests/ipc_iceoryx2.rs drives the Rust one: a server process answers and drops the
request exactly between look's two reads. Run by tests/ipc_python.rs in target/ipc-venv;
exits non-zero (an AssertionError) if look takes that answer for a vanished server.

    python tests/ipc_look.py SERVICE_NAME
"""

import ctypes
import os
import subprocess
import sys
import time

import iceoryx2 as iox2

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tools"))
from nesypr_client import look  # noqa: E402


def service(node, name):
    return (
        node.service_builder(iox2.ServiceName.new(name))
        .request_response(ctypes.c_uint64, ctypes.c_uint64)
        .open_or_create()
    )


def server(name):
    """Answers the first request on cue (a line on stdin), drops it at once, as the daemon
    does, and lives on until stdin closes."""
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    srv = service(node, name).server_builder().create()
    print("ready", flush=True)
    deadline = time.monotonic() + 60
    while True:
        active = srv.receive()
        if active is not None:
            break
        assert time.monotonic() < deadline, "no request came"
        time.sleep(0.001)
    print("received", flush=True)
    sys.stdin.readline()
    active.send_copy(ctypes.c_uint64(active.payload().contents.value + 1))
    active.delete()
    print("answered", flush=True)
    sys.stdin.read()


def main(name):
    srv = subprocess.Popen(
        [sys.executable, __file__, name, "server"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        check(name, srv)
    finally:
        srv.kill()
        srv.wait()
    print("look: waiting, answered, gone")


def check(name, srv):
    assert srv.stdout.readline().strip() == "ready"
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    client = service(node, name).client_builder().create()
    pending = client.send_copy(ctypes.c_uint64(41))
    assert srv.stdout.readline().strip() == "received"

    first = []

    def receive_then_cue():
        r = pending.receive()
        first.append(r)
        # The server answers and lets go of the request between the two reads.
        srv.stdin.write("answer\n")
        srv.stdin.flush()
        assert srv.stdout.readline().strip() == "answered"
        return r

    seen, _ = look(lambda: pending.is_connected, receive_then_cue)
    assert first == [None], f"no answer yet at the first receive: {first}"
    assert not pending.is_connected, "iceoryx2: disconnected once the server dropped it"
    assert seen == "waiting", f"an answer after an empty receive is no vanished server: {seen}"
    seen, r = look(lambda: pending.is_connected, pending.receive)
    assert seen == "answered", seen
    assert r.payload().contents.value == 42
    r.delete()
    seen, _ = look(lambda: pending.is_connected, pending.receive)
    assert seen == "gone", f"answered and let go: {seen}"
    srv.stdin.close()
    assert srv.wait(timeout=30) == 0


if __name__ == "__main__":
    iox2.set_log_level(iox2.LogLevel.Error)
    if len(sys.argv) == 3 and sys.argv[2] == "server":
        server(sys.argv[1])
    else:
        main(sys.argv[1])
