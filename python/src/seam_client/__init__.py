"""seam-client: the policy-server side of the seam link protocol (docs/protocol.md).

Standard library and numpy only. The wire codec (:mod:`.codec`, :mod:`.messages`,
:mod:`.header`, :mod:`.postcard`, :mod:`.mac`, :mod:`.session`, :mod:`.replay`,
:mod:`.fragment`, :mod:`.cobs`) is usable on its own; :class:`Client` and :func:`serve` are the API a
PyTorch or JAX policy server wraps::

    from seam_client import Client
    with Client(("127.0.0.1", 7400), key="link.key") as c:
        c.connect()          # the handshake (a session under keys of its own), clock sync
        while True:
            req = c.recv_request(timeout=1.0, latest=True)
            if req is not None:
                c.send_chunk(req.request_id, req.t_obs_us, my_policy(req.state))
"""

from .client import Client, ClientStats, RejectNotice, Request, RobotShape
from .codec import LinkCounters, Received, Receiver, Sender, encode_datagrams
from .cobs import FrameDecoder, FrameError, cobs_decode, cobs_encode, encode_frame
from .constants import Kind
from .errors import DropReason, HelloRefused, LinkError, NoSession
from .header import Header
from .mac import hkdf, load_key
from .messages import (
    Chunk, Hello, InferenceRequest, Message, Method, Reject, RejectReason, RunState, Status,
    StatusCounters, Telemetry, TimeSyncReply, TimeSyncRequest, decode_body, encode_body,
)
from .serve import ServeStats, serve
from .session import Initiator, Role, SessionKeys, fresh_nonce, hello_key, session_key
from .timesync import ClockSync
from .transport import StreamTransport, UdpTransport, monotonic_us
from .validate import LinkConfig

__version__ = "0.1.0"

__all__ = [
    "Client", "ClientStats", "RejectNotice", "Request", "RobotShape",
    "LinkCounters", "Received", "Receiver", "Sender", "encode_datagrams",
    "FrameDecoder", "FrameError", "cobs_decode", "cobs_encode", "encode_frame",
    "Kind", "DropReason", "HelloRefused", "LinkError", "NoSession", "Header", "hkdf", "load_key",
    "Chunk", "Hello", "InferenceRequest", "Message", "Method", "Reject", "RejectReason",
    "RunState", "Status", "StatusCounters", "Telemetry", "TimeSyncReply", "TimeSyncRequest",
    "decode_body", "encode_body", "ServeStats", "serve", "ClockSync", "StreamTransport",
    "UdpTransport", "monotonic_us", "LinkConfig",
    "Initiator", "Role", "SessionKeys", "fresh_nonce", "hello_key", "session_key",
]
