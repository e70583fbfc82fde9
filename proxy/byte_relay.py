"""A do-nothing TCP relay: the floor of what any proxy adds, for the latency benchmark.

It accepts connections and pipes their bytes to a target and back, unread: no websocket
framing, no msgpack, and (with ``os.splice``, on Linux) not even a copy into user space; each
chunk goes on as soon as it arrives. What a round trip through it costs over a direct one is
the price of the extra hop on the machine at hand (two more loopback transfers and two more
process wake-ups), which no relay that looks at the messages can go under.

    python -m proxy.byte_relay --port P --target-host H --target-port Q
"""

from __future__ import annotations

import argparse
import os
import socket
import threading

_CHUNK = 1 << 20
_F_SETPIPE_SZ = 1031  # fcntl command (Linux)


def _pump_splice(src: socket.socket, dst: socket.socket) -> None:
    read_end, write_end = os.pipe()
    try:
        import fcntl

        fcntl.fcntl(write_end, _F_SETPIPE_SZ, _CHUNK)
    except OSError:
        pass  # a smaller pipe only means more splices
    try:
        while n := os.splice(src.fileno(), write_end, _CHUNK):
            while n:
                n -= os.splice(read_end, dst.fileno(), n)
    finally:
        os.close(read_end)
        os.close(write_end)


def _pump_copy(src: socket.socket, dst: socket.socket) -> None:
    buffer = memoryview(bytearray(_CHUNK))
    while n := src.recv_into(buffer):
        dst.sendall(buffer[:n])


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        (_pump_splice if hasattr(os, "splice") else _pump_copy)(src, dst)
    except OSError:
        pass  # the other side went away
    finally:
        for sock, how in ((dst, socket.SHUT_WR), (src, socket.SHUT_RD)):
            try:
                sock.shutdown(how)
            except OSError:
                pass


def serve(port: int, target: tuple[str, int], host: str = "127.0.0.1") -> None:
    """Relay every connection to `port` to `target`, two threads a connection, until killed."""
    with socket.create_server((host, port)) as listener:
        while True:
            client, _ = listener.accept()
            try:
                upstream = socket.create_connection(target)
            except OSError:
                client.close()
                continue
            for sock in (client, upstream):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=_pump, args=(src, dst), daemon=True).start()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m proxy.byte_relay", description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--target-host", default="127.0.0.1")
    parser.add_argument("--target-port", type=int, required=True)
    args = parser.parse_args(argv)
    serve(args.port, (args.target_host, args.target_port), args.host)


if __name__ == "__main__":
    main()
