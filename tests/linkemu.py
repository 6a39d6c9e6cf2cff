"""Links with latency and loss between network namespaces, for the test cluster (tests/slurmcluster.py).

This kernel has no netem qdisc, so the links are a switch in user space: each namespace gets a TAP
device whose frames this process reads, holds for `--delay-ms` and hands to the port their destination
MAC was last seen on (every other port for broadcasts and unknown MACs), dropping each with probability
`--loss`. Every frame between two namespaces crosses it, so TCP between hosts sees the delay and the loss
for the whole run. A link is cut silently by setting its device down inside its namespace
(`ip -n NS link set DEV down`): the frames stop, the processes behind it go on.

    python tests/linkemu.py --delay-ms 2 --loss 0.001 NS:DEV:ADDR/PREFIX ...

Ports whose DEV differs form separate segments (two networks, e.g. eth0 and ib0). It prints "ready" once
every device is up in its namespace, and runs until SIGTERM; the TAP devices go with it.
"""

from __future__ import annotations

import argparse
import collections
import fcntl
import os
import random
import selectors
import signal
import struct
import subprocess
import sys
import time

TUNSETIFF = 0x400454CA
IFF_TAP, IFF_NO_PI = 0x0002, 0x1000
MTU = 16000  # jumbo frames: a tenth of the frames (and of this process's CPU) at the same bytes
BROADCAST = b"\xff" * 6


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def open_tap(name: str) -> int:
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TAP | IFF_NO_PI))
    return fd


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--delay-ms", type=float, default=2.0)
    ap.add_argument("--loss", type=float, default=0.001)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("ports", nargs="+", help="NS:DEV:ADDR/PREFIX")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    fds: list[int] = []
    segment: list[str] = []
    tag = f"le{os.getpid() % 100000}"
    for k, spec in enumerate(args.ports):
        ns, dev, addr = spec.split(":")
        tmp = f"{tag}p{k}"
        fds.append(open_tap(tmp))
        segment.append(dev)
        _ip("link", "set", tmp, "netns", ns)  # the fd stays this process's end of it
        _ip("-n", ns, "link", "set", tmp, "name", dev)
        _ip("-n", ns, "link", "set", dev, "mtu", str(MTU))
        _ip("-n", ns, "addr", "add", addr, "dev", dev)
        _ip("-n", ns, "link", "set", dev, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
    stop = False

    def on_term(_s, _f) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    sel = selectors.DefaultSelector()
    for port, fd in enumerate(fds):
        sel.register(fd, selectors.EVENT_READ, port)
    where: dict[tuple[str, bytes], int] = {}  # (segment, MAC) -> port
    held: collections.deque[tuple[float, int, bytes]] = collections.deque()  # due times only grow: FIFO
    delay = args.delay_ms / 1000.0
    print("ready", flush=True)
    while not stop:
        timeout = max(0.0, held[0][0] - time.monotonic()) if held else 0.2
        try:
            events = sel.select(timeout)
        except InterruptedError:
            continue
        for key, _ in events:
            port = key.data
            seg = segment[port]
            while True:
                try:
                    frame = os.read(fds[port], MTU + 64)
                except (BlockingIOError, OSError):
                    break
                if len(frame) < 14 or rng.random() < args.loss:
                    continue
                where[(seg, frame[6:12])] = port
                dst = frame[0:6]
                to = where.get((seg, dst)) if dst != BROADCAST and not dst[0] & 1 else None
                due = time.monotonic() + delay
                if to is not None:
                    if to != port:
                        held.append((due, to, frame))
                else:
                    held.extend((due, p, frame) for p in range(len(fds)) if p != port and segment[p] == seg)
        now = time.monotonic()
        while held and held[0][0] <= now:
            _, to, frame = held.popleft()
            try:
                os.write(fds[to], frame)
            except OSError:  # the port's device is down (a cut link) or its queue is full: the frame is lost
                pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
