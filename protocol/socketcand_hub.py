"""A userspace CAN hub speaking the socketcand text protocol over TCP.

Any python-can program joins it with::

    can.Bus(interface="socketcand", host="127.0.0.1", port=PORT, channel="vcan0")

and every frame one client sends is forwarded to every *other* client that is
in raw mode on the same channel -- a CAN bus in userspace, for hosts without
SocketCAN (no vcan).  The sender does not get its own frame back: socketcand
serves each client from a CAN_RAW socket, which by default does not receive
its own transmissions (``CAN_RAW_RECV_OWN_MSGS`` off), and python-can's
socketcand client has no ``receive_own_messages`` option.

The protocol subset, as spoken by python-can's client
(can/interfaces/socketcand/socketcand.py) and linux-can/socketcand::

    hub -> client   < hi >                              on connect
    client -> hub   < open vcan0 >        hub -> < ok >  (or < error ... >)
    client -> hub   < rawmode >           hub -> < ok >
    client -> hub   < send 123 3 1 a ff > (id hex, length hex, bytes hex)
    hub -> client   < frame 123 1712345678.123456 010AFF >
    client -> hub   < echo >              hub -> < echo >
    client -> hub   < bcmmode >           hub -> < ok >  (stops frame delivery)

Classic CAN data frames only (0..8 bytes): the text protocol has no flags for
remote, error or FD frames, and python-can's client sends none of them.

Standard identifiers are written with 3 hex digits and extended ones with 8:
python-can tells them apart by that length only.  Frame data goes out as one
run of hex digits (python-can parses it with ``bytearray.fromhex``).

python-can reads each handshake reply with a single ``recv`` and compares it
exactly, so a frame arriving right behind the rawmode ``< ok >`` would break
its handshake.  A new raw-mode client therefore starts *receiving* frames only
``join_settle`` seconds (default 50 ms) after its ``< ok >``; it can send at
once.  Frames on the bus before that are, for it, frames sent before it joined.

Robustness: malformed commands are logged, counted and ignored (before raw
mode they are answered with ``< error ... >``, which python-can's handshake
turns into an exception on its side); a client that sends an over-long
command without ``>`` is dropped.  Each client has its own bounded send
queue: a slow or stalled client loses frames (counted as drops), it never
blocks the hub or the other clients. Limits on clients, queues, total buffered
bytes, input rate and accept failures: protocol/hub_limits.py (the policy).

One thread, one ``selectors`` loop, non-blocking sockets, TCP_NODELAY (and
TCP_QUICKACK after every read, on Linux) for latency.  Use it in-process
(``SocketcandHub(port=0).start()`` ... ``.stop()``) or as ``hil bus``.
"""
from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, asdict

import can

from .hub_limits import BACKLOGGED, COMMANDS_PER_TURN, DEFAULT_CHANNEL, DEFAULT_HOST, DEFAULT_PORT, HubLimits, RateLimitedLog, TokenBucket

log = logging.getLogger(__name__)

_READ = selectors.EVENT_READ
_WRITE = selectors.EVENT_WRITE
_QUICKACK = getattr(socket, "TCP_QUICKACK", None)
_MAX_LOGGED_BAD = 10  # per client, then only debug-level logging


class CommandError(ValueError):
    """A client command the hub cannot understand."""


# --------------------------------------------------------------------------- codec

def parse_send(tokens: list[str]) -> tuple[int, bool, bytes]:
    """Parse the arguments of ``< send ID LEN B0 B1 ... >`` (all hex).

    Returns (arbitration_id, is_extended_id, data).  An id written with 8 hex
    digits is extended, any shorter one standard (python-can writes 3 and 8): a
    standard id above 0x7FF is refused, never widened to an extended frame.
    """
    if len(tokens) < 2:
        raise CommandError("send needs an id and a length")
    id_text, len_text, byte_texts = tokens[0], tokens[1], tokens[2:]
    try:
        can_id = int(id_text, 16)
        length = int(len_text, 16)
        data = bytes(int(b, 16) for b in byte_texts)
    except ValueError as exc:  # also bytes() of a value > 255
        raise CommandError(f"bad hex in send: {exc}") from None
    if not 0 <= length <= 8:
        raise CommandError(f"length {length} not in 0..8")
    if len(data) != length:
        raise CommandError(f"length {length} but {len(data)} data bytes")
    extended = len(id_text) >= 8
    if can_id < 0 or can_id > (0x1FFFFFFF if extended else 0x7FF):
        raise CommandError(f"id {id_text} out of range for a{'n extended' if extended else ' standard'} frame")
    return can_id, extended, data


def format_frame(can_id: int, extended: bool, data: bytes, timestamp: float) -> bytes:
    """The ``< frame ... >`` line the hub sends (socketcand raw-mode format)."""
    id_text = f"{can_id:08X}" if extended else f"{can_id:03X}"
    # Empty data still gets its separating space: python-can splits on " " and
    # needs the (empty) third field.
    return f"< frame {id_text} {timestamp:.6f} {data.hex().upper()} >".encode("ascii")


# --------------------------------------------------------------------------- state

@dataclass
class ClientStats:
    name: str
    channel: str | None = None
    mode: str = "new"          # new -> bcm (after open) -> raw (after rawmode)
    frames_in: int = 0         # frames this client sent to the bus
    frames_out: int = 0        # frames delivered (queued) to this client
    drops: int = 0             # frames lost because its send queue was full
    bad_commands: int = 0


class _Client:
    def __init__(self, sock: socket.socket, name: str, max_rate: float):
        self.sock = sock
        self.stats = ClientStats(name=name)
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.events = _READ
        self.receive_from = float("inf")  # monotonic time it starts receiving frames
        self.closed = False
        self.reading = True              # False while throttled or with commands left to serve
        self.bucket = TokenBucket(max_rate)
        self.stalled_since: float | None = None  # its queue is full: it gets no frames (counted as drops)
        self.stalled_at = 0              # the channel's frame count when it stalled
        self.own_since_stall = 0         # frames it sent itself since (not drops)
        self.blocked = False             # its socket took less than offered at the last write


class _LocalEndpoint:
    """The hub's in-process member (:class:`HostedBus`): a raw-mode client without a socket.
    Frames from the TCP clients wait in ``inbox`` (bounded, as a CAN controller's receive
    FIFO: beyond ``capacity`` the oldest is kept and the new one dropped, counted)."""

    def __init__(self, channel: str, capacity: int):
        self.stats = ClientStats(name="local", channel=channel, mode="raw")
        self.inbox: deque[tuple[int, bool, bytes, float]] = deque()
        self.capacity = capacity
        self.closed = False


class SocketcandHub:
    """A socketcand-protocol CAN hub: one TCP listener, any number of clients.

    ``channels`` lists the channel names clients may open (``None``: any name).
    ``max_queue_bytes`` bounds each client's pending output (about 40 bytes a
    frame); beyond it frames for that client are dropped and counted.
    ``client_sndbuf`` sets SO_SNDBUF of each client socket (None: kernel
    autotuning, which on loopback grows to megabytes): together they bound
    how far a client that stops reading can fall behind before frames drop,
    as a CAN controller's receive FIFO would.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = 0,
        channels: tuple[str, ...] | list[str] | None = (DEFAULT_CHANNEL,),
        max_queue_bytes: int = 1 << 20,
        join_settle: float = 0.05,
        max_command_bytes: int = 4096,
        client_sndbuf: int | None = 256 * 1024,
        max_clients: int = HubLimits.max_clients,
        max_total_bytes: int = HubLimits.max_total_bytes,
        max_rate: float = HubLimits.max_rate,
        stall_timeout_s: float = HubLimits.stall_timeout_s,
        accept_backoff_s: float = HubLimits.accept_backoff_s,
    ):
        self.host = host
        self.requested_port = port
        self.channels = None if channels is None else tuple(channels)
        self.max_queue_bytes = max_queue_bytes
        self.join_settle = join_settle
        self.max_command_bytes = max_command_bytes
        self.client_sndbuf = client_sndbuf
        self.max_clients = max_clients
        self.max_total_bytes = max_total_bytes
        self.max_rate = max_rate
        self.stall_timeout_s = stall_timeout_s
        self.accept_backoff_s = accept_backoff_s
        self._buffered = 0                       # bytes queued for all clients
        self._backlog: set[_Client] = set()      # clients with commands left to serve
        self._throttled: dict[_Client, float] = {}  # client -> when it may send again
        self._listener_paused_until = 0.0
        self._receivers: dict[str | None, list[_Client]] | None = None  # per channel, not stalled
        self._channel_frames: dict[str | None, int] = {}
        self._next_housekeeping = 0.0
        self._rlog = RateLimitedLog(log, 1.0)

        self._listener: socket.socket | None = None
        self._address: tuple[str, int] | None = None  # kept after stop()
        self._sel: selectors.BaseSelector | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._clients: dict[int, _Client] = {}  # fileno -> client
        self._local: _LocalEndpoint | None = None  # open_local(): this process is on the bus too
        self._dirty: set[_Client] = set()
        self._turn_frames: dict[str | None, list[tuple[object, bytes]]] = {}  # channel -> (sender, line) this turn
        self._lock = threading.Lock()  # guards _clients and counters for stats()
        self._stop_requested = False
        self._thread: threading.Thread | None = None
        self._running = threading.Event()

        self.frames_received = 0   # frames sent by clients
        self.frames_forwarded = 0  # deliveries (one frame to 3 others = 3)
        self.frames_dropped = 0
        self.bad_commands = 0
        self.clients_total = 0
        self.clients_dropped = 0   # disconnected by the hub for protocol abuse or not reading
        self.clients_refused = 0   # over max_clients
        self.accept_failures = 0
        self.clients_throttled = 0  # times a client was held to max_rate
        self.past_clients: list[ClientStats] = []

    # ------------------------------------------------------------- lifecycle

    def bind(self) -> "SocketcandHub":
        """Create the listening socket (idempotent); ``.port`` is valid after."""
        if self._listener is not None:
            return self
        lst = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            lst.bind((self.host, self.requested_port))
        except OSError:
            lst.close()
            raise
        lst.listen(64)
        lst.setblocking(False)
        self._listener = lst
        self._address = lst.getsockname()[:2]
        self._stop_requested = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(lst, _READ, "listener")
        self._sel.register(self._wake_r, _READ, "wake")
        return self

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) bound; binds first if needed; still valid after stop()."""
        if self._address is None:
            self.bind()
        return self._address

    @property
    def port(self) -> int:
        return self.address[1]

    def start(self) -> "SocketcandHub":
        """Serve in a background (daemon) thread; returns self."""
        self.bind()
        self._thread = threading.Thread(target=self.serve_forever, name="socketcand-hub", daemon=True)
        self._thread.start()
        self._running.wait(5)
        return self

    def request_stop(self) -> None:
        """Ask the loop to end (safe from other threads and signal handlers)."""
        self._stop_requested = True
        wake = self._wake_w
        if wake is not None:
            try:
                wake.send(b"x")
            except OSError:  # already closed: the loop has ended
                pass

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving, close every connection, join the thread."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def __enter__(self) -> "SocketcandHub":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def serve_forever(self) -> None:
        """Run the event loop in the calling thread until ``request_stop()``."""
        self.bind()
        self._running.set()
        log.info("socketcand hub listening on %s:%d", *self.address)
        try:
            while not self._stop_requested:
                self.poll(1.0)
        finally:
            self._shutdown()

    def poll(self, timeout: float | None) -> None:
        """One turn of the event loop: wait up to ``timeout`` s for sockets, serve them,
        flush what is pending. ``serve_forever`` runs it in a loop; :class:`HostedBus`
        runs it from its ``recv`` (no thread)."""
        now = time.monotonic()
        if self._backlog:
            timeout = 0.0
        else:
            wake_at = min(self._throttled.values(), default=float("inf"))
            if self._listener_paused_until:
                wake_at = min(wake_at, self._listener_paused_until)
            if wake_at < float("inf"):
                timeout = max(0.0, wake_at - now) if timeout is None else max(0.0, min(timeout, wake_at - now))
        for key, mask in self._sel.select(timeout=timeout):
            if key.data == "listener":
                self._accept()
            elif key.data == "wake":
                self._drain_wake()
            else:
                self._guarded(key.data, mask)
        now = time.monotonic()
        if self._throttled:
            for client in [c for c, t in self._throttled.items() if t <= now]:
                del self._throttled[client]
                self._backlog.add(client)
        if self._backlog:
            for client in list(self._backlog):  # one turn each: no client holds the others back
                self._backlog.discard(client)
                if not client.closed:
                    self._guarded_input(client)
        if now >= self._next_housekeeping:
            self._housekeeping(now)
        self._flush_dirty()

    def _flush_dirty(self) -> None:
        """Write out what was queued this turn; a client whose socket was full at its last
        write waits for the selector to say it is writable (no send() into a full socket)."""
        self._fan_out()
        while self._dirty:
            client = self._dirty.pop()
            if not client.blocked:
                self._guarded(client, _WRITE)

    def _housekeeping(self, now: float) -> None:
        self._next_housekeeping = now + 0.25
        if self._listener_paused_until and now >= self._listener_paused_until:
            self._listener_paused_until = 0.0
            if self._listener is not None:
                self._sel.register(self._listener, _READ, "listener")
        for client in list(self._clients.values()):
            if client.stalled_since is not None and now - client.stalled_since > self.stall_timeout_s:
                self.clients_dropped += 1
                self._close(client, f"not reading for {self.stall_timeout_s:g} s")

    def _guarded_input(self, client: _Client) -> None:
        try:
            self._serve_input(client)
        except Exception:
            log.exception("client %s: internal error, disconnecting it", client.stats.name)
            self._close(client, "internal error")

    # ------------------------------------------------------------- local endpoint

    def open_local(self, channel: str = DEFAULT_CHANNEL, capacity: int = 10000) -> _LocalEndpoint:
        """Put this process on the bus as a raw-mode member of ``channel`` (see HostedBus)."""
        if self.channels is not None and channel not in self.channels:
            raise ValueError(f"channel {channel!r}: this hub serves {', '.join(self.channels)}")
        self.bind()
        self._local = _LocalEndpoint(channel, capacity)
        return self._local

    def send_local(self, can_id: int, extended: bool, data: bytes) -> None:
        """A frame from the local endpoint to every raw-mode TCP client, written out now."""
        self._forward(self._local, can_id, extended, data)
        self._flush_dirty()

    def _guarded(self, client: _Client, mask: int) -> None:
        """Serve one client event; a bug triggered by one client drops that client, not the hub."""
        try:
            if mask & _READ and not client.closed:
                self._on_readable(client)
            if mask & _WRITE and not client.closed:
                client.blocked = False
                self._flush(client)
        except Exception:
            log.exception("client %s: internal error, disconnecting it", client.stats.name)
            self._close(client, "internal error")

    def _shutdown(self) -> None:
        for client in list(self._clients.values()):
            self._close(client, "hub stopping")
        for sock in (self._listener, self._wake_r, self._wake_w):
            if sock is not None:
                sock.close()
        if self._sel is not None:
            self._sel.close()
        self._listener = self._wake_r = self._wake_w = self._sel = None
        self._running.clear()
        log.info("socketcand hub stopped: %s", self._totals())

    # ------------------------------------------------------------- statistics

    def _totals(self) -> dict:
        return {
            "frames_received": self.frames_received,
            "frames_forwarded": self.frames_forwarded,
            "frames_dropped": self.frames_dropped,
            "bad_commands": self.bad_commands,
            "clients_total": self.clients_total,
            "clients_dropped": self.clients_dropped,
            "clients_refused": self.clients_refused,
            "clients_throttled": self.clients_throttled,
            "accept_failures": self.accept_failures,
            "buffered_bytes": self._buffered,
        }

    def stats(self) -> dict:
        """Snapshot: hub totals, ``clients`` (connected) and ``past_clients``."""
        with self._lock:
            for c in self._clients.values():
                self._settle_drops(c)
            out = self._totals()
            out["clients"] = [asdict(c.stats) for c in self._clients.values()]
            out["past_clients"] = [asdict(s) for s in self.past_clients]
        return out

    def receiving_clients(self, channel: str | None = None) -> int:
        """Number of clients currently receiving frames (raw mode, settled)."""
        now = time.monotonic()
        with self._lock:
            return sum(
                1 for c in self._clients.values()
                if c.stats.mode == "raw" and c.receive_from <= now
                and (channel is None or c.stats.channel == channel)
            )

    def wait_for_clients(self, n: int, timeout: float = 5.0, channel: str | None = None) -> bool:
        """Wait until at least ``n`` clients receive frames (for tests/tools)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.receiving_clients(channel) >= n:
                return True
            time.sleep(0.005)
        return False

    # ------------------------------------------------------------- connections

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. EMFILE: pause the listener, log once per interval
                self.accept_failures += 1
                self._rlog.warning("accept", "accept failed: %s; not accepting for %g s", exc, self.accept_backoff_s)
                self._listener_paused_until = time.monotonic() + self.accept_backoff_s
                try:
                    self._sel.unregister(self._listener)
                except (KeyError, ValueError):
                    pass
                return
            if len(self._clients) >= self.max_clients:
                self.clients_refused += 1
                self._rlog.warning("refused", "client %s:%d refused: %d clients connected (--max-clients)", addr[0], addr[1], len(self._clients))
                try:
                    sock.setblocking(False)
                    sock.send(b"< error too many clients >")
                except OSError:
                    pass
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self.client_sndbuf:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.client_sndbuf)
            client = _Client(sock, f"{addr[0]}:{addr[1]}", self.max_rate)
            with self._lock:
                self._clients[sock.fileno()] = client
                self.clients_total += 1
            self._sel.register(sock, _READ, client)
            log.info("client %s connected", client.stats.name)
            self._reply(client, b"< hi >")

    def _close(self, client: _Client, reason: str) -> None:
        if client.closed:
            return
        self._settle_drops(client)
        client.closed = True
        self._dirty.discard(client)
        self._backlog.discard(client)
        self._throttled.pop(client, None)
        self._buffered -= len(client.outbuf)
        client.outbuf.clear()
        self._receivers = None
        try:
            self._sel.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        with self._lock:
            self._clients.pop(client.sock.fileno(), None)
            self.past_clients.append(client.stats)
            del self.past_clients[:-100]  # keep the last 100
        client.sock.close()
        s = client.stats
        log.info("client %s closed (%s): in=%d out=%d drops=%d bad=%d",
                 s.name, reason, s.frames_in, s.frames_out, s.drops, s.bad_commands)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass

    # ------------------------------------------------------------- input

    def _on_readable(self, client: _Client) -> None:
        try:
            data = client.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._close(client, f"recv failed: {exc}")
            return
        if not data:
            self._close(client, "disconnected")
            return
        if _QUICKACK is not None:
            try:
                client.sock.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)
            except OSError:
                pass
        client.inbuf += data
        self._serve_input(client)

    def _serve_input(self, client: _Client) -> None:
        """Serve the complete commands in ``client.inbuf``: at most COMMANDS_PER_TURN, and
        its frames at most at ``max_rate``; the rest waits (the socket is not read meanwhile)."""
        buf = client.inbuf
        served = 0
        now = time.monotonic()
        while not client.closed:
            start = buf.find(b"<")
            if start < 0:
                if buf.strip():
                    self._bad(client, f"text outside < >: {bytes(buf[:60])!r}")
                buf.clear()
                break
            if buf[:start].strip():
                self._bad(client, f"text outside < >: {bytes(buf[:min(start, 60)])!r}")
            end = buf.find(b">", start)
            if end < 0:
                del buf[:start]
                if len(buf) > self.max_command_bytes:
                    self.clients_dropped += 1
                    self._close(client, f"command longer than {self.max_command_bytes} bytes")
                break
            if served >= COMMANDS_PER_TURN:
                self._backlog.add(client)
                self._set_reading(client, False)
                return
            if buf[start + 1:end].lstrip().startswith(b"send") and not client.bucket.take(now):
                self.clients_throttled += 1
                self._throttled[client] = client.bucket.ready_at()
                self._set_reading(client, False)
                return
            command = bytes(buf[start + 1:end])
            del buf[:end + 1]
            served += 1
            self._on_command(client, command)
        if not client.closed:
            self._set_reading(client, True)

    def _bad(self, client: _Client, what: str) -> None:
        client.stats.bad_commands += 1
        self.bad_commands += 1
        level = logging.WARNING if client.stats.bad_commands <= _MAX_LOGGED_BAD else logging.DEBUG
        log.log(level, "client %s: %s (ignored)", client.stats.name, what)

    def _on_command(self, client: _Client, command: bytes) -> None:
        try:
            tokens = command.decode("ascii").split()
        except UnicodeDecodeError:
            self._bad(client, f"non-ASCII command {command[:60]!r}")
            return
        if not tokens:
            self._bad(client, "empty command")
            return
        verb, args = tokens[0], tokens[1:]
        mode = client.stats.mode

        if verb == "send" and mode in ("bcm", "raw"):
            try:
                can_id, extended, data = parse_send(args)
            except CommandError as exc:
                self._bad(client, f"{exc} in {command[:60]!r}")
                return
            self._forward(client, can_id, extended, data)
        elif verb == "echo":
            self._reply(client, b"< echo >")
        elif verb == "open" and mode == "new":
            if len(args) != 1:
                self._reply(client, b"< error open needs one channel name >")
                self._bad(client, f"bad open {command[:60]!r}")
            elif self.channels is not None and args[0] not in self.channels:
                self._reply(client, b"< error could not open bus >")
                self._bad(client, f"unknown channel {args[0]!r} (serving {', '.join(self.channels)})")
            else:
                client.stats.channel = args[0]
                client.stats.mode = "bcm"
                self._receivers = None
                self._reply(client, b"< ok >")
        elif verb == "rawmode" and mode in ("bcm", "raw"):
            if mode != "raw":
                client.stats.mode = "raw"
                client.receive_from = time.monotonic() + self.join_settle
                self._receivers = None
            self._reply(client, b"< ok >")
        elif verb == "bcmmode" and mode in ("bcm", "raw"):
            client.stats.mode = "bcm"
            client.receive_from = float("inf")
            self._receivers = None
            self._reply(client, b"< ok >")
        else:
            # In raw mode an "< error ... >" line would be misparsed by python-can
            # as an error frame, so there the bad command is only logged.
            if mode != "raw":
                self._reply(client, b"< error unknown or unsupported command >")
            self._bad(client, f"unsupported command in {mode} mode: {command[:60]!r}")

    # ------------------------------------------------------------- output

    def _forward(self, sender: _Client, can_id: int, extended: bool, data: bytes) -> None:
        sender.stats.frames_in += 1
        self.frames_received += 1
        stamp = time.time()
        line = format_frame(can_id, extended, data, stamp)
        now = time.monotonic()
        local = self._local
        if local is not None and local is not sender and local.stats.channel == sender.stats.channel:
            if len(local.inbox) < local.capacity:
                local.inbox.append((can_id, extended, data, stamp))
                local.stats.frames_out += 1
                self.frames_forwarded += 1
            else:
                local.stats.drops += 1
                self.frames_dropped += 1
        channel = sender.stats.channel
        self._channel_frames[channel] = self._channel_frames.get(channel, 0) + 1
        if isinstance(sender, _Client) and sender.stalled_since is not None:
            sender.own_since_stall += 1
        # Fanned out once per turn (_fan_out): one append per receiver and turn, not per frame,
        # so 200 receivers cost the loop the same whether a turn carries 1 frame or 100.
        self._turn_frames.setdefault(channel, []).append((sender, line))

    def _fan_out(self) -> None:
        """This turn's frames, per channel, to each receiver (its own frames left out)."""
        if not self._turn_frames:
            return
        now = time.monotonic()
        turn, self._turn_frames = self._turn_frames, {}
        for channel, frames in turn.items():
            senders = {s for s, _ in frames}
            whole = b"".join(line for _, line in frames)
            for client in self._receivers_of(channel):
                if client.receive_from > now:
                    continue
                lines = None  # this client's lines, when they are not the whole turn's
                if client in senders:
                    lines = [line for s, line in frames if s is not client]
                    if not lines:
                        continue
                    data, count = b"".join(lines), len(lines)
                else:
                    data, count = whole, len(frames)
                queued = len(client.outbuf)
                if self._buffered > self.max_total_bytes and queued >= BACKLOGGED:
                    self._stall(client, now, count)
                    continue
                if queued + len(data) > self.max_queue_bytes:
                    # what fits goes out, as frame by frame; the rest is dropped and it stalls
                    lines = lines or [line for _, line in frames]
                    room, fit = self.max_queue_bytes - queued, 0
                    while fit < len(lines) and len(lines[fit]) <= room:
                        room -= len(lines[fit])
                        fit += 1
                    data, count = b"".join(lines[:fit]), fit
                    self._stall(client, now, len(lines) - fit)
                if not count:
                    continue
                client.outbuf += data
                self._buffered += len(data)
                client.stats.frames_out += count
                self.frames_forwarded += count
                self._dirty.add(client)

    def _receivers_of(self, channel: str | None) -> list[_Client]:
        if self._receivers is None:
            self._receivers = {}
            for c in self._clients.values():
                if c.stats.mode == "raw" and c.stalled_since is None:
                    self._receivers.setdefault(c.stats.channel, []).append(c)
        return self._receivers.get(channel, ())

    def _stall(self, client: _Client, now: float, dropped: int = 1) -> None:
        """``client``'s queue is full: ``dropped`` frames of this turn did not fit; it gets no
        frames until it has read some (each one it misses is a drop, counted when it is back
        or gone)."""
        client.stats.drops += dropped
        self.frames_dropped += dropped
        client.stalled_since = now
        client.stalled_at = self._channel_frames.get(client.stats.channel, 0)
        client.own_since_stall = 0
        self._receivers = None
        self._rlog.warning("stall", "client %s is not reading: frames for it are dropped", client.stats.name)

    def _settle_drops(self, client: _Client, resume: bool = False) -> None:
        if client.stalled_since is None:
            return
        count = self._channel_frames.get(client.stats.channel, 0)
        missed = count - client.stalled_at - client.own_since_stall
        client.stats.drops += missed
        self.frames_dropped += missed
        client.stalled_at, client.own_since_stall = count, 0
        if resume:
            client.stalled_since = None
            self._receivers = None

    def _reply(self, client: _Client, line: bytes) -> None:
        if len(client.outbuf) + len(line) > self.max_queue_bytes:
            self.clients_dropped += 1
            self._close(client, "not reading its replies")
            return
        client.outbuf += line
        self._buffered += len(line)
        self._flush(client)

    def _set_reading(self, client: _Client, on: bool) -> None:
        if client.reading != on:
            client.reading = on
            self._update_events(client)

    def _update_events(self, client: _Client) -> None:
        wanted = (_READ if client.reading else 0) | (_WRITE if client.outbuf else 0)
        if wanted == client.events:
            return
        if client.events == 0:
            self._sel.register(client.sock, wanted, client)
        elif wanted == 0:
            self._sel.unregister(client.sock)
        else:
            self._sel.modify(client.sock, wanted, client)
        client.events = wanted

    def _flush(self, client: _Client) -> None:
        if client.outbuf:
            try:
                sent = client.sock.send(client.outbuf)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as exc:
                self._close(client, f"send failed: {exc}")
                return
            client.blocked = sent < len(client.outbuf)
            del client.outbuf[:sent]
            self._buffered -= sent
            if sent and client.stalled_since is not None and len(client.outbuf) <= self.max_queue_bytes // 2:
                self._settle_drops(client, resume=True)
        self._update_events(client)


# --------------------------------------------------------------------------- hosted bus

class HostedBus(can.BusABC):
    """python-can interface ``hil-host``: this process *hosts* the bus. It is a socketcand
    hub (the same protocol and rules as ``hil bus``) with this process as one more
    member: its frames go straight to the TCP clients, theirs come back from ``recv``.

    One process and one hop fewer than ``hil bus`` + two clients: a rig started with
    ``hil rig -i hil-host -c vcan0 --bus-kwargs port=29536`` is joined by an unchanged
    supervisor with ``-i socketcand -c vcan0 --bus-kwargs host=127.0.0.1 port=29536``,
    as a drive on a real bus is. No thread: the hub runs inside ``recv`` (and ``send``
    writes out at once), so the hosting program must keep calling ``recv`` -- a rig's
    serve loop does.
    """

    def __init__(self, channel: str = DEFAULT_CHANNEL, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 receive_capacity: int = 10000, **kwargs):
        self.channel = channel
        self.hub = SocketcandHub(host=host, port=port, channels=(channel,))
        self._local = self.hub.open_local(channel, receive_capacity)
        self.channel_info = f"hil-host {channel} on {self.hub.address[0]}:{self.hub.port}"
        super().__init__(channel=channel, **kwargs)

    @property
    def port(self) -> int:
        return self.hub.port

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd or msg.is_remote_frame or msg.is_error_frame or len(msg.data) > 8:
            raise can.CanOperationError(
                f"hil-host carries classic CAN data frames of 0..8 bytes (the socketcand text protocol), got {msg}")
        self.hub.send_local(msg.arbitration_id, msg.is_extended_id, bytes(msg.data))

    def _recv_internal(self, timeout: float | None):
        inbox = self._local.inbox
        if not inbox:
            deadline = None if timeout is None else time.monotonic() + timeout
            while True:
                remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
                self.hub.poll(remaining)
                if inbox or remaining == 0.0:
                    break
            if not inbox:
                return None, False
        can_id, extended, data, stamp = inbox.popleft()
        return can.Message(arbitration_id=can_id, is_extended_id=extended, data=data, timestamp=stamp,
                           channel=self.channel, is_rx=True), False

    def shutdown(self) -> None:
        self.hub._shutdown()
        super().shutdown()


# --------------------------------------------------------------------------- latency

_MASTER_IDS = (0x080, 0x201, 0x202, 0x203)  # SYNC + 3 RPDO per cycle
_DRIVE_IDS = (0x181, 0x182, 0x183)          # 3 TPDO per cycle


def quiet_python_can_socketcand_logging() -> None:
    """Silence python-can's socketcand client logging.

    The client reads 1024 bytes at a time and logs a WARNING whenever a read
    ends inside a frame line -- routine under load, not an error. When the
    connection fails it logs an ERROR with a traceback and raises too; the
    callers here report what they raise in one line of their own.
    """
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.CRITICAL)


def _latency_worker(role, host, port, channel, cycles, period, tcp_tune, ready, go, results):
    """One side of measure_latency(), in its own process (its own GIL)."""
    import struct

    import can

    quiet_python_can_socketcand_logging()
    bus = can.Bus(interface="socketcand", host=host, port=port, channel=channel, tcp_tune=tcp_tune)
    tx_ids, expected = (_MASTER_IDS, 3 * cycles) if role == "master" else (_DRIVE_IDS, 4 * cycles)
    latencies: list[float] = []

    def receive() -> None:
        deadline = time.monotonic() + cycles * period + 20.0
        while len(latencies) < expected and time.monotonic() < deadline:
            msg = bus.recv(0.1)
            if msg is not None:
                (sent_ns,) = struct.unpack("<Q", msg.data)
                latencies.append((time.perf_counter_ns() - sent_ns) / 1000.0)

    receiver = threading.Thread(target=receive)
    receiver.start()
    ready.put(role)
    go.wait()
    overruns = 0
    start = time.perf_counter()
    for k in range(cycles):
        delay = start + k * period - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        elif -delay > period:
            overruns += 1
        for arb in tx_ids:
            bus.send(can.Message(arbitration_id=arb, is_extended_id=False,
                                 data=struct.pack("<Q", time.perf_counter_ns())))
    receiver.join()
    bus.shutdown()
    results.put((role, latencies, overruns))


def measure_latency(host: str, port: int, channel: str = DEFAULT_CHANNEL, *,
                    cycles: int = 1000, period: float = 0.001, tcp_tune: bool = True,
                    settle: float = 0.2) -> dict:
    """One-way frame latency through a hub for a 1 kHz CANopen-like load.

    Two python-can socketcand clients in two processes (like supervisor and
    rig): the "master" sends SYNC + 3 RPDOs each period, the "drives" 3 TPDOs.
    Every frame carries its CLOCK_MONOTONIC send time (``perf_counter_ns``,
    system-wide on Linux), the receiving process computes send-to-recv()
    latency.  Returns microsecond percentiles, frame counts, loss and the
    senders' overruns (cycles started more than one period late).
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # no inherited hub sockets or threads
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=_latency_worker, daemon=True,
                         args=(role, host, port, channel, cycles, period, tcp_tune, ready, go, results))
             for role in ("master", "drives")]
    for p in procs:
        p.start()
    try:
        for _ in procs:
            ready.get(timeout=30)
        time.sleep(settle)  # both clients past the hub's join_settle
        go.set()
        by_role = {}
        for _ in procs:
            role, lat, overruns = results.get(timeout=cycles * period + 60)
            by_role[role] = (lat, overruns)
    finally:
        for p in procs:
            p.join(5)
            if p.is_alive():
                p.terminate()
    samples = sorted(by_role["master"][0] + by_role["drives"][0])
    sent = 7 * cycles

    def pct(p: float) -> float:
        return samples[min(len(samples) - 1, int(p / 100.0 * len(samples)))] if samples else float("nan")

    return {
        "frames_sent": sent,
        "frames_received": len(samples),
        "frames_lost": sent - len(samples),
        "p50_us": pct(50),
        "p90_us": pct(90),
        "p99_us": pct(99),
        "max_us": samples[-1] if samples else float("nan"),
        "overruns": by_role["master"][1] + by_role["drives"][1],
        "cycles": cycles,
        "period_s": period,
        "tcp_tune": tcp_tune,
    }
