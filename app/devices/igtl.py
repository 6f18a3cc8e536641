"""OpenIGTLink adapters: an EM tracker fed by TRANSFORM messages, and a transform sender.

:class:`IgtlTracker` connects as a client to an OpenIGTLink server (PLUS ``PlusServer``,
3D Slicer, a vendor bridge) and turns every TRANSFORM message of one device name into a
:class:`~app.devices.base.TrackerSample`. ``pyigtl``'s own client keeps only the latest message
per device name and never notices that the server went away, so this module runs its own
receive thread on a plain TCP socket and uses ``pyigtl`` only to parse the messages; every
message is queued, none is dropped.

Status encoding (as sent by PLUS, header version 2 with metadata):

* ``TransformStatus`` metadata: ``OK``, ``MISSING``, ``OUT_OF_VIEW``, ``OUT_OF_VOLUME``,
  ``INVALID``, ``REQ_TIMEOUT``, ``PATH_NOT_FOUND``, ``SWITCH1_IS_ON`` .. ``SWITCH3_IS_ON``,
  ``UNKNOWN`` (case-insensitive);
* ``TransformValid`` metadata: ``1`` / ``0`` (PLUS writes a C++ bool through the integer
  overload); ``true`` / ``false`` are also accepted;
* a message without metadata (header version 1) is taken as valid, as PLUS itself does.

PLUS answers a client in the highest header version that client has sent it, starting at 1,
and header version 1 has no metadata: a client that never sends gets no status, and a
dropped-out sensor then comes as a valid pose (``SendValidTransformsOnly`` false) or as
silence. :class:`IgtlTracker` therefore sends one header-version-2 ``GET_STATUS`` message when
it connects, and warns once if the first messages still come without metadata.

3D Slicer (SlicerOpenIGTLink's connector) relays a transform node with the same key: it sends
``TransformStatus`` set to the node's ``TransformStatus`` attribute, which holds the status
that came in with it (from PLUS), or ``OK`` when the node has none; it also adds its own
``MRMLNodeName`` metadata, which is ignored here. So one rule serves both sources.

A TRANSFORM message has no status-code field of its own (status codes live in separate
OpenIGTLink STATUS messages, which are ignored here). A matrix with NaN or inf is invalid.

A matrix that is not rigid (:func:`~app.devices.base.is_rigid_pose`: scaled, sheared, all
zeros) is invalid too. Silence is a dropout: when no message for the device has come for
``silence_s``, :meth:`IgtlTracker.read` returns a ``MISSING`` sample (one per ``silence_s``), so
the consumers' dropout handling sees it; TCP keep-alive probes notice a dead peer whose
connection was never closed.

Clock: ``t_s`` is on this process's ``time.monotonic()`` clock, like every device's. A message's
own timestamp (the sender's wall clock) is mapped onto it by an offset, the smallest
reception-minus-source difference seen (:class:`SourceClock`), so the spacing of the source's
timestamps is kept and network jitter is not added.

Frames and units: the matrix is ``em_T_tip`` (sensor in the field generator's / reference
frame) in mm, as streamed; it is widened from the wire's float32 to float64.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections import deque

import numpy as np
import pyigtl
from numpy.typing import ArrayLike, NDArray
from pyigtl.messages import CRC64, MessageBase

from app.devices.base import DeviceError, TrackerSample, TrackerStatus, is_rigid_pose

__all__ = ["IgtlTracker", "IgtlTransformSender", "SourceClock", "push_transform",
           "status_from_metadata"]

logger = logging.getLogger(__name__)

_HEADER_SIZE = MessageBase.IGTL_HEADER_SIZE  # 58 bytes
_MAX_BODY_BYTES = 256 * 1024 * 1024  # anything larger means the stream is out of sync
_POLL_S = 0.1  # socket timeout: how quickly the threads notice a stop request
_DEVICE_NAME_BYTES = 20  # the header's device-name field
_HEADER = struct.Struct("> H 12s 20s II Q Q")  # version, type, name, s, frac, body size, CRC
_NO_STATUS_WARN_AFTER = 20  # messages without metadata before the warning that none has status

# PLUS ToolStatus strings -> TrackerStatus (anything not listed -> INVALID).
_PLUS_STATUS = {
    "OK": TrackerStatus.OK,
    "MISSING": TrackerStatus.MISSING,
    "REQ_TIMEOUT": TrackerStatus.MISSING,
    "OUT_OF_VIEW": TrackerStatus.OUT_OF_VIEW,
    "OUT_OF_VOLUME": TrackerStatus.OUT_OF_VIEW,
    "INVALID": TrackerStatus.INVALID,
    "PATH_NOT_FOUND": TrackerStatus.INVALID,
    "UNKNOWN": TrackerStatus.INVALID,
}
_FALSE_STRINGS = {"0", "false", "no", "off", "\x00"}


class _ConnectionLost(Exception):
    """The peer closed the connection or the socket failed (internal)."""


def status_from_metadata(metadata: dict[str, str]) -> str:
    """The :class:`TrackerStatus` that a TRANSFORM message's metadata announces.

    Parameters
    ----------
    metadata : dict of str to str
        The message's header-v2 metadata (empty for header version 1).

    Returns
    -------
    str
        ``TrackerStatus.OK`` when neither ``TransformStatus`` nor ``TransformValid`` says
        otherwise; ``OUT_OF_VIEW`` for ``OUT_OF_VIEW`` / ``OUT_OF_VOLUME``; ``MISSING`` for
        ``MISSING`` / ``REQ_TIMEOUT``; ``INVALID`` for every other non-OK status, and for
        ``TransformValid`` false with an OK or absent ``TransformStatus``.
    """
    status = TrackerStatus.OK
    raw_status = metadata.get("TransformStatus")
    if raw_status is not None:
        key = raw_status.strip().upper()
        status = _PLUS_STATUS.get(key, TrackerStatus.INVALID)
        if key not in _PLUS_STATUS:
            logger.debug("TransformStatus %r taken as invalid", raw_status)
    raw_valid = metadata.get("TransformValid")
    if (raw_valid is not None and raw_valid.strip().lower() in _FALSE_STRINGS
            and status == TrackerStatus.OK):
        status = TrackerStatus.INVALID
    return status


class SourceClock:
    """Maps a sender's timestamps onto ``time.monotonic()``.

    The offset is the smallest reception-minus-source difference seen (the fastest message's
    delay): a mapped time is never later than its reception, and the source's spacing is kept
    except where a faster message lowers the offset (a step shorter by the difference, rare
    after the first messages). Mapped times never go back: a lower offset that would put a
    message before the previous one gives it the previous one's time. When a difference
    exceeds the offset by more than ``resync_s`` (the sender's clock was set back, or the
    network held a message that long) the offset is taken anew from it.
    """

    def __init__(self, resync_s: float = 1.0) -> None:
        self.resync_s = float(resync_s)
        self.offset_s: float | None = None
        self._last = -math.inf

    def __call__(self, t_source_s: float, t_received_s: float) -> float:
        """The monotonic time of a message stamped ``t_source_s`` (0: none) that arrived at
        ``t_received_s``."""
        if not (t_source_s > 0.0 and np.isfinite(t_source_s)):
            t = t_received_s
        else:
            d = t_received_s - t_source_s
            if self.offset_s is None or d < self.offset_s or d > self.offset_s + self.resync_s:
                self.offset_s = d
            t = t_source_s + self.offset_s
        self._last = max(t, self._last)
        return self._last


def _parse_header(header: bytes) -> dict:
    """The header fields as ``pyigtl`` names them. Unlike ``pyigtl``'s own parser, a name or
    type that is not valid UTF-8 (another device's name cut inside a character) does not
    raise: it is decoded with replacement characters, and so never matches ours."""
    version, kind, name, seconds, frac, body_size, _crc = _HEADER.unpack(header)
    return {
        "header_version": version,
        "message_type": kind.decode("utf8", errors="replace").rstrip(" \t\r\n\0"),
        "device_name": name.decode("utf8", errors="replace").rstrip(" \t\r\n\0"),
        "timestamp": float(seconds) + float(frac) / 2.0 ** 32,
        "body_size": body_size,
    }


def _status_request() -> bytes:
    """A header-version-2 ``GET_STATUS`` message (empty content, no metadata): sent once on
    connecting, so that PLUS answers with header version 2 and its status metadata."""
    body = struct.pack("> H H I I", 12, 0, 0, 0)  # the extended header alone
    header = _HEADER.pack(2, b"GET_STATUS", b"", 0, 0, len(body), CRC64(body))
    return header + body


def _keep_alive(sock: socket.socket) -> None:
    """TCP keep-alive probes: a peer that vanished without closing (cable pulled, host
    down) is noticed within about 10 s instead of never (where the platform allows)."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in (("TCP_KEEPIDLE", 4), ("TCP_KEEPINTVL", 2), ("TCP_KEEPCNT", 3)):
        if hasattr(socket, name):
            sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, name), value)


def _recv_exact(sock: socket.socket, n: int, stop: threading.Event) -> bytes | None:
    """Read exactly ``n`` bytes; None if ``stop`` was set; raises _ConnectionLost on EOF/error."""
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        if stop.is_set():
            return None
        try:
            k = sock.recv_into(view[got:], n - got)
        except TimeoutError:
            continue
        except OSError as exc:
            raise _ConnectionLost(f"socket error: {exc}") from exc
        if k == 0:
            raise _ConnectionLost("the server closed the connection")
        got += k
    return bytes(buf)


class IgtlTracker:
    """EM tracker fed by OpenIGTLink TRANSFORM messages (satisfies :class:`Tracker`).

    Parameters
    ----------
    host, port : str, int
        The OpenIGTLink server (PlusServer's default port is 18944).
    device_name : str
        The TRANSFORM device name to follow (PLUS names it ``<From>To<To>``, e.g.
        ``ToolToReference``). Names longer than 20 characters match PLUS's truncated header
        name together with its ``IGTL_DEVICE_NAME`` metadata.
    connect_timeout_s : float
        How long :meth:`start` waits for the TCP connection.
    silence_s : float
        After this long without a message for ``device_name``, :meth:`read` returns a
        ``MISSING`` sample (and another each ``silence_s`` the silence lasts).
    request_status : bool
        Send the header-version-2 ``GET_STATUS`` message on connecting (see the module
        docstring); off only for a server that cannot take it.

    Notes
    -----
    ``t_s`` is on ``time.monotonic()``: the message's own timestamp (PLUS and Slicer send UTC
    seconds since 1970 from the source's clock) through a :class:`SourceClock`, or the
    reception time when the message has none.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 18944,
                 device_name: str = "ToolToReference", *, connect_timeout_s: float = 5.0,
                 silence_s: float = 1.0, request_status: bool = True) -> None:
        if not device_name:
            raise ValueError("device_name must not be empty")
        if not connect_timeout_s > 0:
            raise ValueError(f"connect_timeout_s must be > 0, got {connect_timeout_s}")
        if not silence_s > 0:
            raise ValueError(f"silence_s must be > 0, got {silence_s}")
        self.host = host
        self.port = int(port)
        self.device_name = device_name
        self.connect_timeout_s = float(connect_timeout_s)
        self._header_name = device_name.encode("utf8")[:_DEVICE_NAME_BYTES].decode(
            "utf8", errors="ignore")
        self._lock = threading.Lock()
        self._samples: deque[TrackerSample] = deque()
        self._error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._closed = False
        self._n_received = 0
        self.silence_s = float(silence_s)
        self.request_status = bool(request_status)
        self._clock = SourceClock()
        self._last_rx = 0.0  # monotonic time of the last message for us (or of connecting)
        self._n_without_status = 0
        self._has_status: bool | None = None

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Connect and start receiving.

        Raises
        ------
        DeviceError
            If the tracker is closed, or the server cannot be reached within
            ``connect_timeout_s``.
        """
        if self._closed:
            raise DeviceError("IgtlTracker is closed")
        if self._thread is not None and self._thread.is_alive():
            return
        self._join_thread()
        where = f"{self.host}:{self.port}"
        try:
            sock = socket.create_connection((self.host, self.port),
                                            timeout=self.connect_timeout_s)
        except TimeoutError as exc:
            raise DeviceError(f"OpenIGTLink server {where} did not answer within "
                              f"{self.connect_timeout_s:g} s") from exc
        except OSError as exc:
            raise DeviceError(f"cannot connect to OpenIGTLink server {where}: {exc}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        _keep_alive(sock)
        if self.request_status:
            try:
                sock.sendall(_status_request())
            except OSError as exc:
                sock.close()
                raise DeviceError(f"OpenIGTLink server {where} dropped the connection: "
                                  f"{exc}") from exc
        sock.settimeout(_POLL_S)
        with self._lock:
            self._error = None
            self._last_rx = time.monotonic()
        self._stop.clear()
        self._sock = sock
        self._thread = threading.Thread(target=self._receive_loop, args=(sock,),
                                        name=f"spreg-igtl-rx-{self.device_name}", daemon=True)
        self._thread.start()
        logger.info("IgtlTracker connected to %s, following %r", where, self.device_name)

    def read(self) -> list[TrackerSample]:
        """Every sample received since the last call, oldest first.

        Returns
        -------
        list of TrackerSample
            Possibly empty. Samples buffered before a connection loss are returned first;
            the call after that raises. A ``MISSING`` sample stands for each ``silence_s``
            without a message for ``device_name``.

        Raises
        ------
        DeviceError
            When the connection was lost (and nothing is left in the buffer), or the
            tracker is not started.
        """
        now = time.monotonic()
        with self._lock:
            samples = list(self._samples)
            self._samples.clear()
            error = self._error
            if (not samples and error is None and self._thread is not None
                    and now - self._last_rx >= self.silence_s):
                self._last_rx = now  # the next one after another silence_s
                samples = [TrackerSample(t_s=now, em_T_tip=None, valid=False,
                                         status=TrackerStatus.MISSING)]
                logger.warning("OpenIGTLink %r: no message for %.1f s, taken as a dropout",
                               self.device_name, self.silence_s)
        if samples:
            return samples
        if error is not None:
            raise DeviceError(error)
        if self._thread is None or self._closed:
            raise DeviceError("IgtlTracker is not started")
        return []

    def stop(self) -> None:
        """Stop receiving and close the connection (samples not yet read are kept)."""
        self._join_thread()

    def close(self) -> None:
        """Stop and release everything; the tracker cannot be restarted."""
        self._join_thread()
        self._closed = True
        with self._lock:
            self._samples.clear()

    @property
    def is_connected(self) -> bool:
        """True while the receive thread runs on a live connection."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def n_received(self) -> int:
        """TRANSFORM messages for ``device_name`` received since construction."""
        return self._n_received

    @property
    def reports_status(self) -> bool | None:
        """Whether the server sends status metadata with its transforms (None until enough
        messages came to tell): without it a dropout cannot be told from a valid pose."""
        return self._has_status

    def __enter__(self) -> IgtlTracker:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _join_thread(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
            if thread.is_alive():  # pragma: no cover - recv is bounded by _POLL_S
                logger.warning("IgtlTracker receive thread did not stop")
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _receive_loop(self, sock: socket.socket) -> None:
        where = f"{self.host}:{self.port}"
        try:
            while not self._stop.is_set():
                header = _recv_exact(sock, _HEADER_SIZE, self._stop)
                if header is None:
                    break
                t_rx = time.monotonic()
                fields = _parse_header(header)
                crc = struct.unpack(">Q", header[50:58])[0]
                body_size = int(fields["body_size"])
                if body_size > _MAX_BODY_BYTES:
                    raise _ConnectionLost(f"implausible message body size {body_size} "
                                          "(stream out of sync)")
                body = _recv_exact(sock, body_size, self._stop)
                if body is None:
                    break
                if fields["message_type"] != "TRANSFORM":
                    continue
                sample = self._to_sample(fields, body, crc, t_rx)
                if sample is None:
                    continue
                with self._lock:
                    self._samples.append(sample)
                    self._n_received += 1
                    self._last_rx = t_rx
        except _ConnectionLost as exc:
            msg = f"OpenIGTLink connection to {where} lost: {exc}"
            logger.error(msg)
            with self._lock:
                self._error = msg
        except Exception as exc:  # a parsing bug must not die silently
            msg = f"OpenIGTLink receive from {where} failed: {exc!r}"
            logger.exception(msg)
            with self._lock:
                self._error = msg
        finally:
            sock.close()

    def _to_sample(self, fields: dict, body: bytes, crc: int,
                   t_rx: float) -> TrackerSample | None:
        """A sample for our device name, or None for other devices."""
        name = fields["device_name"]
        if name not in (self.device_name, self._header_name):
            return None
        t_s = self._clock(float(fields["timestamp"]), t_rx)
        if CRC64(body) != crc:
            logger.warning("TRANSFORM %r: CRC mismatch, sample marked invalid", name)
            return TrackerSample(t_s=t_s, em_T_tip=None, valid=False,
                                 status=TrackerStatus.INVALID)
        msg = pyigtl.TransformMessage()
        try:
            msg.unpack(fields, body)
        except Exception as exc:
            logger.warning("TRANSFORM %r: cannot unpack (%r), sample marked invalid", name, exc)
            return TrackerSample(t_s=t_s, em_T_tip=None, valid=False,
                                 status=TrackerStatus.INVALID)
        metadata = {str(k): str(v) for k, v in msg.metadata.items()}
        if name != self.device_name:
            # truncated header name: PLUS puts the full name in IGTL_DEVICE_NAME
            if metadata.get("IGTL_DEVICE_NAME", name) != self.device_name:
                return None
        self._note_status(bool(metadata))
        status = status_from_metadata(metadata)
        matrix = np.asarray(msg.matrix, dtype=np.float64)
        if status == TrackerStatus.OK and not is_rigid_pose(matrix):
            if np.all(np.isfinite(matrix)):
                logger.warning("TRANSFORM %r: not a rigid pose, sample marked invalid", name)
            status = TrackerStatus.INVALID
        if status != TrackerStatus.OK:
            return TrackerSample(t_s=t_s, em_T_tip=None, valid=False, status=status)
        return TrackerSample(t_s=t_s, em_T_tip=matrix, valid=True, status=TrackerStatus.OK)


    def _note_status(self, has_metadata: bool) -> None:
        if self._has_status is not None:
            return
        if has_metadata:
            self._has_status = True
            return
        self._n_without_status += 1
        if self._n_without_status >= _NO_STATUS_WARN_AFTER:
            self._has_status = False
            logger.warning(
                "OpenIGTLink %r: %d transforms without status metadata (header version 1): a "
                "sensor dropout cannot be told from a valid pose. Have the server send header "
                "version 2 (PLUS: it does after this client's GET_STATUS)", self.device_name,
                self._n_without_status)


class IgtlTransformSender:
    """Pushes a 4x4 transform as OpenIGTLink TRANSFORM messages (e.g. ``CT_T_EM`` to Slicer).

    Parameters
    ----------
    host, port : str, int
        As a client (default): the server to connect to (Slicer's OpenIGTLinkIF server,
        port 18944 by default). As a server: the address to listen on (``port=0`` picks a
        free port, see :attr:`port`).
    device_name : str
        TRANSFORM device name (at most 20 bytes).
    as_server : bool
        Listen and send to every client that connects (a new client first gets the last
        transform sent), instead of connecting to a server.

    Notes
    -----
    Messages are header version 1 (no metadata), which every OpenIGTLink receiver accepts.
    The matrix goes on the wire as float32, in the caller's units (mm).
    """

    def __init__(self, host: str, port: int, device_name: str = "EMToCT", *,
                 as_server: bool = False, connect_timeout_s: float = 5.0) -> None:
        if not device_name or len(device_name.encode("utf8")) > _DEVICE_NAME_BYTES:
            raise ValueError(f"device_name must have 1..20 bytes, got {device_name!r}")
        self.host = host
        self.device_name = device_name
        self.as_server = as_server
        self._lock = threading.Lock()
        self._clients: list[socket.socket] = []
        self._last: bytes | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._closed = False
        where = f"{host}:{port}"
        if as_server:
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                listener.bind((host, int(port)))
                listener.listen(4)
            except OSError as exc:
                listener.close()
                raise DeviceError(f"cannot listen for OpenIGTLink clients on {where}: "
                                  f"{exc}") from exc
            listener.settimeout(_POLL_S)
            self._listener = listener
            self.port = int(listener.getsockname()[1])
            self._thread = threading.Thread(target=self._accept_loop,
                                            name=f"spreg-igtl-tx-{device_name}", daemon=True)
            self._thread.start()
            logger.info("IgtlTransformSender listening on %s:%d", host, self.port)
        else:
            self.port = int(port)
            try:
                sock = socket.create_connection((host, self.port), timeout=connect_timeout_s)
            except OSError as exc:
                raise DeviceError(f"cannot connect to OpenIGTLink server {where}: "
                                  f"{exc}") from exc
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._clients.append(sock)
            logger.info("IgtlTransformSender connected to %s", where)

    @property
    def n_clients(self) -> int:
        """Connected peers (at most 1 as a client)."""
        with self._lock:
            return len(self._clients)

    def send(self, matrix_4x4: ArrayLike, timestamp: float | None = None) -> None:
        """Send one transform.

        Parameters
        ----------
        matrix_4x4 : (4, 4) array_like
            Finite homogeneous transform ``a_T_b`` (mm); the last row is not sent.
        timestamp : float, optional
            Message timestamp (seconds since 1970, the OpenIGTLink convention); now if None.

        Raises
        ------
        ValueError
            If the matrix is not a finite 4x4.
        DeviceError
            If closed, or (as a client) the connection is lost.
        """
        m: NDArray[np.float64] = np.asarray(matrix_4x4, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"transform must be 4x4, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("transform must be finite (no NaN/inf)")
        if self._closed:
            raise DeviceError("IgtlTransformSender is closed")
        if timestamp is not None and not (np.isfinite(timestamp) and timestamp >= 0):
            raise ValueError(f"timestamp must be finite and >= 0, got {timestamp}")
        msg = pyigtl.TransformMessage(m, timestamp=timestamp, device_name=self.device_name)
        data = msg.pack()
        with self._lock:  # one lock for all writes: messages never interleave on a socket
            self._last = data
            failed = [c for c in self._clients if not self._sendall(c, data)]
            self._clients = [c for c in self._clients if c not in failed]
        for c in failed:
            c.close()
        if failed and not self.as_server:
            raise DeviceError(f"OpenIGTLink connection to {self.host}:{self.port} lost")

    def close(self) -> None:
        """Stop listening and close every connection."""
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        with self._lock:
            clients, self._clients = self._clients, []
        for c in clients:
            c.close()

    def __enter__(self) -> IgtlTransformSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @staticmethod
    def _sendall(sock: socket.socket, data: bytes) -> bool:
        try:
            sock.sendall(data)
        except OSError as exc:
            logger.warning("OpenIGTLink send failed, dropping peer: %s", exc)
            return False
        return True

    def _accept_loop(self) -> None:
        listener = self._listener
        if listener is None:  # pragma: no cover
            return
        while not self._stop.is_set():
            try:
                conn, addr = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            conn.settimeout(5.0)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            logger.info("OpenIGTLink client %s:%d connected", *addr[:2])
            with self._lock:
                ok = self._last is None or self._sendall(conn, self._last)
                if ok:
                    self._clients.append(conn)
            if not ok:
                conn.close()


def push_transform(ct_T_em: ArrayLike, host: str, port: int, device_name: str = "EMToCT",
                   timeout_s: float = 5.0, *, timestamp: float | None = None) -> None:
    """Connect to an OpenIGTLink server, send one TRANSFORM message and disconnect.

    Parameters
    ----------
    ct_T_em : (4, 4) array_like
        The matrix to send as is (the registration result: EM tracker -> CT LPS, mm). Slicer
        uses received numbers as RAS; see :func:`app.pipeline.export.slicer_to_parent_ras`
        for the matrix a Slicer receiver needs.
    host, port : str, int
        The server (Slicer's OpenIGTLinkIF listens on 18944 by default).
    device_name : str
        TRANSFORM device name, at most 20 bytes. The default follows PLUS's ``<From>To<To>``
        naming: ``ct_T_em`` maps EM into CT.
    timeout_s : float
        Bound on the connection and on the send, so that a dead peer cannot hang the caller.
    timestamp : float, optional
        Seconds since 1970; now if None.

    Raises
    ------
    ValueError
        If the matrix is not a finite rigid 4x4, the device name is too long, or
        ``timeout_s`` is not positive.
    DeviceError
        If the server cannot be reached within ``timeout_s`` or the connection drops.
    """
    if not timeout_s > 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
    m = np.asarray(ct_T_em, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"transform must be a finite 4x4, got shape {m.shape}")
    if not is_rigid_pose(m):  # a navigation system would move the tool by a scaled or skewed map
        raise ValueError("transform is not rigid (a rotation and a translation): not sent")
    with IgtlTransformSender(host, port, device_name, connect_timeout_s=timeout_s) as sender:
        sender.send(m, timestamp=timestamp)
