"""rmw_zenoh's names, as its source (rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, rmw_publisher_data.cpp,
attachment_helpers.cpp, qos.cpp) builds them, so that ROS 2 nodes on rmw_zenoh see robotd's topics.

- data key: ``<domain>/<topic without leading slash>/<pkg>::msg::dds_::<Type>_/<type hash>``
- node token: ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>``
- publisher token: ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/MP/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>``
  with every '/' inside a part written '%' (an empty namespace or the root enclave is '%')
- every sample's attachment: int64 sequence number (from 1), int64 source time (ns, wall clock), and the
  publisher's 16-byte GID as zenoh-ext serialises a byte array (its length as one LEB128 byte, 16, then the bytes)
- the GID: XXH3-128 of the publisher's liveliness token, low 64 bits then high 64, little-endian

Jazzy (and later) keys carry the type's RIHS01 hash; Humble's rmw_zenoh has none and writes TypeHashNotSupported.
The keyless 33-byte attachment is rmw_zenoh's since 0.2.4 (Jazzy) and 0.1.2 (Humble); older releases labelled
each field and do not read it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Literal

ADMIN_SPACE = "@ros2_lv"
TYPE_HASH_UNSUPPORTED = "TypeHashNotSupported"  # Humble: rosidl has no type hashes
GID_BYTES = 16  # rmw_zenoh's GID on every distro (Humble's RMW_GID_STORAGE_SIZE of 24 is not used)

Distro = Literal["jazzy", "humble"]

# rmw/types.h enum values, as the QoS part of a token spells them.
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2


@dataclass(frozen=True)
class Qos:
    """The QoS a publisher announces. Deadline, lifespan and liveliness stay at rmw_zenoh's defaults."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def token_part(self) -> str:
        """`<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<s>,<ns>`,
        each field left empty where it is rmw_zenoh's default (reliable, volatile, keep last 42, infinite
        durations, automatic liveliness), as qos_to_keyexpr() writes it."""

        def field(value: int, default: int) -> str:
            return "" if value == default else str(value)

        return (f"{field(self.reliability, RELIABLE)}:{field(self.durability, VOLATILE)}:"
                f"{field(self.history, KEEP_LAST)},{field(self.depth, 42)}:,:,:,,")  # fmt: skip


def mangle(name: str) -> str:
    """A name as one key-expression chunk: '/' becomes '%' (so '/' alone, the root, is '%')."""
    return name.replace("/", "%")


def qualified_topic(namespace: str, topic: str) -> str:
    """The fully qualified topic name, as rcl expands it: an absolute name stays, a relative one goes under the
    node's namespace."""
    if topic.startswith("/"):
        return topic
    return f"{namespace.rstrip('/')}/{topic}"


def dds_type_name(ros_type: str) -> str:
    """'nav_msgs/msg/Odometry' → 'nav_msgs::msg::dds_::Odometry_', the name rmw_zenoh's type support gives."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The key expression the samples of a fully qualified topic are put on."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


@dataclass(frozen=True)
class Node:
    """One ROS node on one Zenoh session (zid: the session's id as zenoh prints it)."""

    domain_id: int
    zid: str
    node_id: int
    name: str
    namespace: str = "/"  # '' and '/' are both the root
    enclave: str = "/"

    def _prefix(self, entity_id: int, kind: str) -> str:
        ns = self.namespace or "/"
        return (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{entity_id}/{kind}/"
                f"{mangle(self.enclave)}/{mangle(ns)}/{mangle(self.name)}")  # fmt: skip

    def token(self) -> str:
        """The node's liveliness token: present while the node exists."""
        return self._prefix(self.node_id, "NN")

    def publisher(self, entity_id: int, topic: str, ros_type: str, type_hash: str, qos: Qos) -> PublisherNames:
        """The names of a publisher of ros_type on topic (relative topics go under the node's namespace)."""
        fq = qualified_topic(self.namespace or "/", topic)
        token = (f"{self._prefix(entity_id, 'MP')}/{mangle(fq)}/{mangle(dds_type_name(ros_type))}/"
                 f"{mangle(type_hash)}/{qos.token_part()}")  # fmt: skip
        return PublisherNames(fq, topic_key(self.domain_id, fq, ros_type, type_hash), token, gid(token))


@dataclass(frozen=True)
class PublisherNames:
    topic: str  # fully qualified
    key: str  # where its samples go
    token: str  # its liveliness token
    gid: bytes  # 16 bytes, in every sample's attachment


_ATTACHMENT = struct.Struct("<qqB16s")


def attachment(seq: int, source_ns: int, gid_bytes: bytes) -> bytes:
    """The 33 bytes rmw_zenoh requires beside every sample (it drops samples without them)."""
    return _ATTACHMENT.pack(seq, source_ns, GID_BYTES, gid_bytes)


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source time in ns, GID) from an attachment; ValueError if it is not one."""
    if len(data) != _ATTACHMENT.size:
        raise ValueError(f"an rmw_zenoh attachment has {_ATTACHMENT.size} bytes, not {len(data)}")
    seq, t_ns, n, g = _ATTACHMENT.unpack(data)
    if n != GID_BYTES:
        raise ValueError(f"the GID's length byte is {n}, not {GID_BYTES}")
    return seq, t_ns, g


def gid(token: str) -> bytes:
    """An entity's GID as rmw_zenoh derives it from its liveliness token."""
    lo, hi = xxh3_128(token.encode())
    return lo.to_bytes(8, "little") + hi.to_bytes(8, "little")


# -- XXH3-128 (seed 0, default secret), the hash rmw_zenoh's simplified_xxhash3.cpp computes ------------------
# Written from the xxHash specification (github.com/Cyan4973/xxHash, doc/xxhash_spec.md); it runs once per
# entity at start-up, so plain integers are fast enough.

_M64 = (1 << 64) - 1
_P32_1, _P32_2, _P32_3 = 0x9E3779B1, 0x85EBCA77, 0xC2B2AE3D
_P64_1, _P64_2, _P64_3 = 0x9E3779B185EBCA87, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9
_P64_4, _P64_5 = 0x85EBCA77C2B2AE63, 0x27D4EB2F165667C5
_MX1, _MX2 = 0x165667919E3779F9, 0x9FB21C651E98DF25
_SECRET = bytes.fromhex(
    "b8fe6c3923a44bbe7c01812cf721ad1cded46de9839097db7240a4a4b7b3671f"
    "cb79e64eccc0e578825ad07dccff7221b8084674f743248ee03590e6813a264c"
    "3c2852bb91c300cb88d0658b1b532ea371644897a20df94e3819ef46a9deacd8"
    "a8fa763fe39c343ff9dcbbc7c70b4f1d8a51e04bcdb45931c89f7ec9d9787364"
    "eac5ac8334d3ebc3c581a0fffa1363eb170ddd51b7f0da49d316552629d4689e"
    "2b16be587d47a1fc8ff8b8d17ad031ce45cb3a8f95160428afd7fbcabb4b407e"
)


def _r64(b: bytes, i: int) -> int:
    return int.from_bytes(b[i : i + 8], "little")


def _r32(b: bytes, i: int) -> int:
    return int.from_bytes(b[i : i + 4], "little")


def _fold(a: int, b: int) -> int:
    p = a * b
    return (p & _M64) ^ (p >> 64)


def _avalanche(h: int) -> int:
    h ^= h >> 37
    h = (h * _MX1) & _M64
    return h ^ (h >> 32)


def _avalanche64(h: int) -> int:  # XXH64's
    h ^= h >> 33
    h = (h * _P64_2) & _M64
    h ^= h >> 29
    h = (h * _P64_3) & _M64
    return h ^ (h >> 32)


def _mix16(b: bytes, i: int, s: int) -> int:
    return _fold(_r64(b, i) ^ _r64(_SECRET, s), _r64(b, i + 8) ^ _r64(_SECRET, s + 8))


def _mix32(lo: int, hi: int, b: bytes, i1: int, i2: int, s: int) -> tuple[int, int]:
    lo = ((lo + _mix16(b, i1, s)) & _M64) ^ ((_r64(b, i2) + _r64(b, i2 + 8)) & _M64)
    hi = ((hi + _mix16(b, i2, s + 16)) & _M64) ^ ((_r64(b, i1) + _r64(b, i1 + 8)) & _M64)
    return lo, hi


def _finish_mid(lo: int, hi: int, n: int) -> tuple[int, int]:
    h_lo = (lo + hi) & _M64
    h_hi = (lo * _P64_1 + hi * _P64_4 + n * _P64_2) & _M64
    return _avalanche(h_lo), (-_avalanche(h_hi)) & _M64


def _short(b: bytes) -> tuple[int, int]:  # 0 to 16 bytes
    n = len(b)
    if n > 8:
        flip_lo = _r64(_SECRET, 32) ^ _r64(_SECRET, 40)
        flip_hi = _r64(_SECRET, 48) ^ _r64(_SECRET, 56)
        in_lo, in_hi = _r64(b, 0), _r64(b, n - 8)
        m = (in_lo ^ in_hi ^ flip_lo) * _P64_1
        m_lo, m_hi = (m & _M64), m >> 64
        m_lo = (m_lo + ((n - 1) << 54)) & _M64
        in_hi ^= flip_hi
        m_hi = (m_hi + in_hi + (in_hi & 0xFFFFFFFF) * (_P32_2 - 1)) & _M64
        m_lo ^= int.from_bytes(m_hi.to_bytes(8, "little"), "big")
        h = m_lo * _P64_2
        h_lo, h_hi = h & _M64, ((h >> 64) + m_hi * _P64_2) & _M64
        return _avalanche(h_lo), _avalanche(h_hi)
    if n >= 4:
        keyed = (_r32(b, 0) + (_r32(b, n - 4) << 32)) ^ (_r64(_SECRET, 16) ^ _r64(_SECRET, 24))
        m = keyed * ((_P64_1 + (n << 2)) & _M64)
        m_lo, m_hi = m & _M64, m >> 64
        m_hi = (m_hi + (m_lo << 1)) & _M64
        m_lo ^= m_hi >> 3
        m_lo ^= m_lo >> 35
        m_lo = (m_lo * _MX2) & _M64
        m_lo ^= m_lo >> 28
        return m_lo, _avalanche(m_hi)
    if n:
        lo32 = (b[0] << 16) | (b[n >> 1] << 24) | b[n - 1] | (n << 8)
        swapped = int.from_bytes(lo32.to_bytes(4, "little"), "big")
        hi32 = ((swapped << 13) | (swapped >> 19)) & 0xFFFFFFFF
        return (_avalanche64(lo32 ^ (_r32(_SECRET, 0) ^ _r32(_SECRET, 4))),
                _avalanche64(hi32 ^ (_r32(_SECRET, 8) ^ _r32(_SECRET, 12))))  # fmt: skip
    return (_avalanche64(_r64(_SECRET, 64) ^ _r64(_SECRET, 72)),
            _avalanche64(_r64(_SECRET, 80) ^ _r64(_SECRET, 88)))  # fmt: skip


def _mid(b: bytes) -> tuple[int, int]:  # 17 to 240 bytes
    n = len(b)
    lo, hi = (n * _P64_1) & _M64, 0
    if n <= 128:
        for k in range(min(3, (n - 1) // 32), -1, -1):  # the outermost pair first: 48/n-64, 32/n-48, 16/n-32, 0/n-16
            lo, hi = _mix32(lo, hi, b, 16 * k, n - 16 * (k + 1), 32 * k)
        return _finish_mid(lo, hi, n)
    for i in range(32, 160, 32):
        lo, hi = _mix32(lo, hi, b, i - 32, i - 16, i - 32)
    lo, hi = _avalanche(lo), _avalanche(hi)
    for i in range(160, n + 1, 32):
        lo, hi = _mix32(lo, hi, b, i - 32, i - 16, 3 + i - 160)
    lo, hi = _mix32(lo, hi, b, n - 16, n - 32, 136 - 17 - 16)
    return _finish_mid(lo, hi, n)


def _stripe(acc: list[int], b: bytes, i: int, s: int) -> None:
    for lane in range(8):
        v = _r64(b, i + 8 * lane)
        k = v ^ _r64(_SECRET, s + 8 * lane)
        acc[lane ^ 1] = (acc[lane ^ 1] + v) & _M64
        acc[lane] = (acc[lane] + (k & 0xFFFFFFFF) * (k >> 32)) & _M64


def _merge(acc: list[int], s: int, start: int) -> int:
    r = start
    for k in range(4):
        r = (r + _fold(acc[2 * k] ^ _r64(_SECRET, s + 16 * k), acc[2 * k + 1] ^ _r64(_SECRET, s + 16 * k + 8))) & _M64
    return _avalanche(r)


def _long(b: bytes) -> tuple[int, int]:  # more than 240 bytes
    n = len(b)
    acc = [_P32_3, _P64_1, _P64_2, _P64_3, _P64_4, _P32_2, _P64_5, _P32_1]
    per_block = (len(_SECRET) - 64) // 8
    block = 64 * per_block
    blocks = (n - 1) // block
    for blk in range(blocks):
        for k in range(per_block):
            _stripe(acc, b, blk * block + 64 * k, 8 * k)
        s = len(_SECRET) - 64
        for lane in range(8):
            a = acc[lane]
            a ^= a >> 47
            a ^= _r64(_SECRET, s + 8 * lane)
            acc[lane] = (a * _P32_1) & _M64
    for k in range(((n - 1) - block * blocks) // 64):
        _stripe(acc, b, blocks * block + 64 * k, 8 * k)
    _stripe(acc, b, n - 64, len(_SECRET) - 64 - 7)
    return (_merge(acc, 11, (n * _P64_1) & _M64),
            _merge(acc, len(_SECRET) - 64 - 11, ~(n * _P64_2) & _M64))  # fmt: skip


def xxh3_128(data: bytes) -> tuple[int, int]:
    """XXH3-128 of data (seed 0) as (low 64 bits, high 64 bits)."""
    if len(data) <= 16:
        return _short(data)
    if len(data) <= 240:
        return _mid(data)
    return _long(data)
