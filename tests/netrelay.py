"""A TCP relay that delays what it forwards: the delay half of ``tc netem`` where the kernel has no sch_netem.

    python -m tests.netrelay LISTEN_HOST:PORT TARGET_HOST:PORT DELAY_FILE

Each connection accepted on LISTEN is forwarded to TARGET; every chunk read in either direction is written on
after the delay [s] that DELAY_FILE holds (re-read every 0.1 s; missing or empty: no delay), in order. With the
loss done by the kernel (iptables' ``statistic`` match on the link), TCP's retransmissions and this delay give the
two-host test the lossy, slow link netem would. Runs until SIGINT or SIGTERM.
"""

from __future__ import annotations

import asyncio
import signal
import sys
import time
from pathlib import Path


class Delay:
    def __init__(self, path: Path) -> None:
        self.path, self.s = path, 0.0

    async def follow(self) -> None:
        while True:
            try:
                text = self.path.read_text().strip()
                self.s = max(0.0, float(text)) if text else 0.0
            except (OSError, ValueError):
                self.s = 0.0
            await asyncio.sleep(0.1)


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: Delay) -> None:
    queue: asyncio.Queue = asyncio.Queue()

    async def read() -> None:
        while data := await reader.read(65536):
            await queue.put((time.monotonic() + delay.s, data))
        await queue.put((0.0, b""))

    async def write() -> None:
        while True:
            due, data = await queue.get()
            if not data:
                break
            if (wait := due - time.monotonic()) > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()

    try:
        await asyncio.gather(read(), write())
    except (ConnectionError, OSError):
        pass
    finally:
        writer.close()


async def main(listen: str, target: str, delay_file: str) -> None:
    delay = Delay(Path(delay_file))
    target_host, target_port = target.rsplit(":", 1)

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection(target_host, int(target_port))
        except OSError:
            writer.close()
            return
        try:
            await asyncio.gather(_pipe(reader, up_writer, delay), _pipe(up_reader, writer, delay))
        except asyncio.CancelledError:  # the relay stops: its connections end with it, quietly
            writer.close()
            up_writer.close()

    host, port = listen.rsplit(":", 1)
    server = await asyncio.start_server(serve, host, int(port))
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    follow = asyncio.create_task(delay.follow())
    async with server:
        await stop.wait()
    follow.cancel()


if __name__ == "__main__":
    asyncio.run(main(*sys.argv[1:4]))
