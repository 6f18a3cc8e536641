"""Loopback tests of the OpenIGTLink adapters against a real pyigtl server/client."""

from __future__ import annotations

import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pyigtl
import pytest

from app.devices.base import DeviceError, Tracker, TrackerStatus
from app.devices.igtl import IgtlTracker, IgtlTransformSender, status_from_metadata

DEVICE = "ToolToReference"
T0 = 1_700_000_000.0  # message timestamps (s since 1970, as PLUS sends)


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    yield
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        alive = [t.name for t in threading.enumerate() if t.name.startswith("spreg-")]
        if not alive:
            return
        time.sleep(0.05)
    pytest.fail(f"threads leaked: {alive}")


@pytest.fixture
def server() -> Iterator[pyigtl.OpenIGTLinkServer]:
    """A real pyigtl server on a free localhost port (its signal handlers undone after)."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    srv = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
    for s, h in handlers.items():
        signal.signal(s, h)
    srv.port = srv.server_address[1]
    yield srv
    if not srv.communication_thread_stop_requested:
        srv.stop()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _matrix(i: int) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    m[:3, 3] = [float(i), -2.0 * i, 0.5]
    return m


def _msg(i: int, matrix: np.ndarray | None = None,
         metadata: dict[str, str] | None = None) -> pyigtl.TransformMessage:
    msg = pyigtl.TransformMessage(_matrix(i) if matrix is None else matrix,
                                  timestamp=T0 + 0.01 * i, device_name=DEVICE)
    if metadata is not None:
        msg.header_version = 2
        msg.metadata = dict(metadata)
    return msg


def _connect(server: pyigtl.OpenIGTLinkServer) -> IgtlTracker:
    tracker = IgtlTracker("127.0.0.1", server.port, DEVICE, connect_timeout_s=2.0)
    tracker.start()
    deadline = time.monotonic() + 3.0
    while not server.is_connected():
        if time.monotonic() > deadline:
            tracker.close()
            pytest.fail("pyigtl server never saw the connection")
        time.sleep(0.01)
    return tracker


def _read_until(tracker: IgtlTracker, n: int, timeout_s: float = 3.0) -> list:
    out: list = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        out += tracker.read()
        time.sleep(0.01)
    return out


@pytest.mark.slow
def test_stream_100hz_5s_every_message_in_order(server: pyigtl.OpenIGTLinkServer) -> None:
    n = 500
    tracker = _connect(server)
    assert isinstance(tracker, Tracker)
    received: list = []
    try:
        t_start = time.monotonic()
        for i in range(n):
            delay = t_start + 0.01 * i - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            # another device's messages interleave and must be ignored
            server.send_message(_msg(i), wait=True)
            if i % 50 == 0:
                other = pyigtl.TransformMessage(np.eye(4), device_name="StylusToReference")
                server.send_message(other, wait=True)
            if i % 7 == 0:  # read while the stream is running
                received += tracker.read()
        received += _read_until(tracker, n - len(received))
        t_end = time.monotonic()
    finally:
        tracker.close()
    assert len(received) == n
    for i, s in enumerate(received):
        assert s.valid and s.status == TrackerStatus.OK
        assert s.em_T_tip.dtype == np.float64
        np.testing.assert_array_equal(s.em_T_tip, _matrix(i))
    # on this process's monotonic clock, in order, with the source's spacing kept (offset by
    # one number) except at the few messages that arrived faster than all before them
    t = np.array([s.t_s for s in received])
    steps = np.diff(t)
    assert np.all(steps >= 0.0)
    assert np.mean(np.abs(steps - 0.01) < 1e-6) >= 0.95
    assert t_start <= t[0] and t[-1] <= t_end


def test_status_metadata_and_nan_become_invalid(server: pyigtl.OpenIGTLinkServer) -> None:
    nan = _matrix(3)
    nan[0, 3] = np.nan
    inf = _matrix(6)
    inf[1, 1] = np.inf
    scaled = _matrix(8)
    scaled[:3, :3] *= 1000.0
    sheared = _matrix(9)
    sheared[0, 1] += 0.5
    msgs = [
        _msg(0),
        _msg(1, metadata={"TransformStatus": "OUT_OF_VIEW", "TransformValid": "0"}),
        _msg(2, metadata={"TransformStatus": "INVALID", "TransformValid": "0"}),
        _msg(3, matrix=nan),
        _msg(4, metadata={"TransformValid": "0"}),
        _msg(5, metadata={"TransformStatus": "OK", "TransformValid": "1"}),
        _msg(6, matrix=inf),
        _msg(7, metadata={"TransformStatus": "MISSING", "TransformValid": "0"}),
        _msg(8, matrix=scaled),  # not a pose: scaled, sheared, all zeros
        _msg(9, matrix=sheared),
        _msg(10, matrix=np.zeros((4, 4))),
    ]
    expected = [TrackerStatus.OK, TrackerStatus.OUT_OF_VIEW, TrackerStatus.INVALID,
                TrackerStatus.INVALID, TrackerStatus.INVALID, TrackerStatus.OK,
                TrackerStatus.INVALID, TrackerStatus.MISSING, TrackerStatus.INVALID,
                TrackerStatus.INVALID, TrackerStatus.INVALID]
    tracker = _connect(server)
    try:
        for m in msgs:
            server.send_message(m, wait=True)
        got = _read_until(tracker, len(msgs))
    finally:
        tracker.close()
    assert [s.status for s in got] == expected
    for s in got:
        assert s.valid == (s.status == TrackerStatus.OK)
        if not s.valid:
            assert s.em_T_tip is None
    np.testing.assert_array_equal(got[5].em_T_tip, _matrix(5))


def test_status_from_metadata_plus_strings() -> None:
    assert status_from_metadata({}) == TrackerStatus.OK
    assert status_from_metadata({"TransformStatus": "out_of_volume"}) == TrackerStatus.OUT_OF_VIEW
    assert status_from_metadata({"TransformStatus": "SWITCH1_IS_ON"}) == TrackerStatus.INVALID
    assert status_from_metadata({"TransformValid": "false"}) == TrackerStatus.INVALID
    assert status_from_metadata({"TransformValid": "1"}) == TrackerStatus.OK


def test_status_from_metadata_as_slicer_relays_it() -> None:
    # SlicerOpenIGTLink sends the node's TransformStatus attribute (default OK) and its name
    relayed = {"MRMLNodeName": "LinearTransform", "TransformStatus": "OK"}
    assert status_from_metadata(relayed) == TrackerStatus.OK
    relayed["TransformStatus"] = "OUT_OF_VIEW"
    assert status_from_metadata(relayed) == TrackerStatus.OUT_OF_VIEW
    relayed["TransformStatus"] = "MISSING"
    assert status_from_metadata(relayed) != TrackerStatus.OK


def test_connection_refused_raises() -> None:
    tracker = IgtlTracker("127.0.0.1", _free_port(), DEVICE, connect_timeout_s=1.0)
    with pytest.raises(DeviceError, match="cannot connect"):
        tracker.start()
    with pytest.raises(DeviceError, match="not started"):
        tracker.read()
    tracker.close()


def test_server_stop_raises_after_buffered_samples(server: pyigtl.OpenIGTLinkServer) -> None:
    tracker = _connect(server)
    try:
        for i in range(10):
            server.send_message(_msg(i), wait=True)
        server.stop()
        deadline = time.monotonic() + 3.0
        while tracker.is_connected and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not tracker.is_connected
        samples = tracker.read()
        assert [s.em_T_tip[0, 3] for s in samples] == list(range(10))
        with pytest.raises(DeviceError, match="lost"):
            tracker.read()
    finally:
        tracker.close()


def test_sender_as_server_to_pyigtl_client() -> None:
    m = _matrix(42)
    m[:3, 3] = [12.25, -3.5, 100.125]
    with IgtlTransformSender("127.0.0.1", 0, as_server=True) as sender:
        client = pyigtl.OpenIGTLinkClient("127.0.0.1", sender.port)
        try:
            deadline = time.monotonic() + 3.0
            while sender.n_clients == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
            assert sender.n_clients == 1
            sender.send(m, timestamp=T0)
            got = client.wait_for_message("EMToCT", timeout=3.0)
        finally:
            client.stop()
    assert got is not None
    np.testing.assert_allclose(got.matrix, m, atol=1e-5)
    assert got.timestamp == pytest.approx(T0, abs=1e-6)


def test_sender_as_client_to_pyigtl_server(server: pyigtl.OpenIGTLinkServer) -> None:
    m = _matrix(7)
    with IgtlTransformSender("127.0.0.1", server.port, "CTToEM") as sender:
        sender.send(m)
        got = server.wait_for_message("CTToEM", timeout=3.0)
        with pytest.raises(ValueError, match="4x4"):
            sender.send(np.eye(3))
        bad = np.eye(4)
        bad[2, 3] = np.nan
        with pytest.raises(ValueError, match="finite"):
            sender.send(bad)
    assert got is not None
    np.testing.assert_allclose(got.matrix, m, atol=1e-5)
    with pytest.raises(DeviceError):
        sender.send(m)


def test_sender_refuses_unreachable_server() -> None:
    with pytest.raises(DeviceError, match="cannot connect"):
        IgtlTransformSender("127.0.0.1", _free_port())


def test_ndi_without_package_names_pip_install(monkeypatch: pytest.MonkeyPatch) -> None:
    # NDI lives here: the only tracker test besides IGTL is this import guard
    monkeypatch.setitem(sys.modules, "sksurgerynditracker", None)
    monkeypatch.setitem(sys.modules, "sksurgerynditracker.nditracker", None)
    from app.devices.ndi import NdiAuroraTracker

    with pytest.raises(DeviceError, match="pip install scikit-surgerynditracker"):
        NdiAuroraTracker()


def test_push_transform_loopback_to_pyigtl_server(server: pyigtl.OpenIGTLinkServer) -> None:
    from app.devices.igtl import push_transform

    ct_T_em = _matrix(3)
    ct_T_em[:3, 3] = [-105.25, 33.5, 812.125]  # float32 holds these exactly
    push_transform(ct_T_em, "127.0.0.1", server.port, "EMToCT", timeout_s=2.0,
                   timestamp=T0)
    got = server.wait_for_message("EMToCT", timeout=3.0)
    assert got is not None
    np.testing.assert_allclose(got.matrix, ct_T_em, atol=1e-5)  # float32 on the wire
    assert got.timestamp == pytest.approx(T0, abs=1e-6)


def test_push_transform_to_closed_port_fails_fast() -> None:
    from app.devices.igtl import push_transform

    with pytest.raises(DeviceError, match=r"cannot connect to OpenIGTLink server 127\.0\.0\.1"):
        push_transform(np.eye(4), "127.0.0.1", _free_port(), timeout_s=1.0)
    with pytest.raises(ValueError, match="finite 4x4"):
        push_transform(np.eye(3), "127.0.0.1", _free_port())
    with pytest.raises(ValueError, match="not rigid"):  # refused before connecting
        push_transform(np.diag([2.0, 2.0, 2.0, 1.0]), "127.0.0.1", _free_port())


class _RawServer:
    """A bare TCP server: accepts one client, sends it the given bytes, keeps what it sends."""

    def __init__(self, to_send: bytes = b"") -> None:
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self.received = b""
        self._to_send = to_send
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        conn, _ = self._listener.accept()
        with conn:
            conn.settimeout(0.05)
            conn.sendall(self._to_send)
            while not self._done.is_set():
                try:
                    chunk = conn.recv(4096)
                except TimeoutError:
                    continue
                if not chunk:
                    break
                self.received += chunk

    def close(self) -> None:
        self._done.set()
        self._thread.join(timeout=2.0)
        self._listener.close()


def test_connecting_asks_for_header_version_2() -> None:
    # PLUS answers in the highest header version its client has sent: a silent client would
    # get version 1, whose messages carry no status, and a dropout would pass as a pose
    raw = _RawServer()
    tracker = IgtlTracker("127.0.0.1", raw.port, DEVICE, connect_timeout_s=2.0)
    tracker.start()
    deadline = time.monotonic() + 3.0
    while len(raw.received) < 58 + 12 and time.monotonic() < deadline:
        time.sleep(0.01)
    tracker.close()
    raw.close()
    fields = pyigtl.messages.MessageBase.parse_header(raw.received[:58])
    assert fields["header_version"] == 2 and fields["message_type"] == "GET_STATUS"
    assert fields["body_size"] == 12 and len(raw.received) == 70  # the extended header only


def test_silence_is_a_dropout_once_per_period(server: pyigtl.OpenIGTLinkServer) -> None:
    tracker = IgtlTracker("127.0.0.1", server.port, DEVICE, connect_timeout_s=2.0,
                          silence_s=0.3)
    tracker.start()
    try:
        server.send_message(_msg(0), wait=True)
        got = _read_until(tracker, 1)
        assert [s.status for s in got] == [TrackerStatus.OK]
        seen: list = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:  # read often: one MISSING per 0.3 s, not per read
            seen += tracker.read()
            time.sleep(0.01)
    finally:
        tracker.close()
    assert 2 <= len(seen) <= 4
    assert all(not s.valid and s.status == TrackerStatus.MISSING for s in seen)
    assert all(np.diff([s.t_s for s in seen]) >= 0.3 - 1e-6)


def test_a_foreign_name_that_is_not_utf8_is_skipped() -> None:
    other = pyigtl.TransformMessage(np.eye(4), timestamp=T0,
                                    device_name="Nadelspitze_zu_RefXY").pack()
    other = other[:14 + 19] + b"\xc3" + other[14 + 20:]  # the name cut inside a character
    ours = _msg(5).pack()
    raw = _RawServer(other + ours)
    tracker = IgtlTracker("127.0.0.1", raw.port, DEVICE, connect_timeout_s=2.0)
    tracker.start()
    try:
        got = _read_until(tracker, 1)
        assert tracker.is_connected
    finally:
        tracker.close()
        raw.close()
    assert len(got) == 1 and got[0].valid
    np.testing.assert_array_equal(got[0].em_T_tip, _matrix(5))


def test_source_clock_keeps_spacing_and_follows_a_reset() -> None:
    from app.devices.igtl import SourceClock

    clock = SourceClock(resync_s=1.0)
    # a source 1.7e9 s ahead, delays 5, 2 and 9 ms: the smallest delay sets the offset
    assert clock(T0, 100.005) == pytest.approx(100.005)
    assert clock(T0 + 0.01, 100.012) == pytest.approx(100.012)
    assert clock(T0 + 0.02, 100.029) == pytest.approx(100.022)  # not the late arrival
    assert clock(T0 - 60.0, 100.03) == pytest.approx(100.03)  # the source's clock set back
    assert clock(T0 - 59.99, 100.045) == pytest.approx(100.04)
    assert clock(0.0, 100.05) == 100.05  # no timestamp: the arrival
    # a first message held 50 ms, then faster ones: the offset drops, time never goes back
    clock = SourceClock(resync_s=1.0)
    got = [clock(T0 + ds, r) for ds, r in ((0.0, 100.050), (0.01, 100.025), (0.02, 100.040),
                                           (0.05, 100.070))]
    assert got == pytest.approx([100.050, 100.050, 100.050, 100.065])


def test_is_rigid_pose() -> None:
    from app.devices.base import is_rigid_pose

    assert is_rigid_pose(_matrix(3))
    m = _matrix(3).astype(np.float32).astype(np.float64)  # the wire's rounding
    assert is_rigid_pose(m)
    mirrored = _matrix(3)
    mirrored[:3, 0] *= -1
    assert not is_rigid_pose(mirrored)
    assert not is_rigid_pose(np.zeros((4, 4)))
    bottom = _matrix(3)
    bottom[3, 0] = 0.5
    assert not is_rigid_pose(bottom)
    assert not is_rigid_pose(np.eye(3))


def test_ndi_skips_repeated_frames_and_refuses_non_rigid(monkeypatch: pytest.MonkeyPatch
                                                        ) -> None:
    import types

    frames = iter([(7, _matrix(1)), (7, _matrix(1)), (8, _matrix(2)), (9, 3.0 * _matrix(3)),
                   (10, np.full((4, 4), np.nan))])

    class FakeNDITracker:  # get_frame's layout: handles, stamps, frame numbers, poses, quality
        def __init__(self, settings: dict) -> None:
            pass

        def start_tracking(self) -> None:
            pass

        def get_frame(self):
            number, pose = next(frames)
            return [1], [0.0], [number], [pose], [0.1]

    module = types.ModuleType("sksurgerynditracker.nditracker")
    module.NDITracker = FakeNDITracker  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "sksurgerynditracker", types.ModuleType("sksurgerynditracker"))
    monkeypatch.setitem(sys.modules, "sksurgerynditracker.nditracker", module)
    from app.devices.ndi import NdiAuroraTracker

    tracker = NdiAuroraTracker()
    tracker.start()
    got = [tracker.read() for _ in range(5)]
    assert [len(g) for g in got] == [1, 0, 1, 1, 1]  # frame 7 once
    assert [g[0].status for g in got if g] == [TrackerStatus.OK, TrackerStatus.OK,
                                               TrackerStatus.INVALID, TrackerStatus.MISSING]
    np.testing.assert_array_equal(got[2][0].em_T_tip, _matrix(2))
