"""Just enough H.264 to repeat a picture without encoding it again.

A camera stream of held renders shows each render for many 50-fps frames.
x264 codes a frame equal to its reference as all-skip macroblocks, but still
analyses every macroblock to find that out: at 224x224, ≈ 85 µs a frame, most
of a 2-fps stream's encode time. The picture it arrives at is fixed by the
stream's parameter sets: a P slice whose every macroblock is skipped, with no
motion (a skipped macroblock's motion is predicted from its neighbours, all
zero here) and no residual, decodes as an exact copy of the picture before it.
:class:`SkipPictures` writes that slice from the encoder's own SPS and PPS, so
only the renders go through the encoder.

Only the features a skip slice's header depends on are read; a stream that
uses one this module does not write (CABAC, several slice groups, weighted
prediction, field coding, a coded picture order count (POC type 0 or 1,
which x264 uses with B-frames), scaling matrices) raises
:class:`Unsupported`, and the caller encodes every frame instead.
"""

from __future__ import annotations

from dataclasses import dataclass

#: profile_idc values whose SPS carries the chroma format and bit-depth fields.
_HIGH_PROFILES = frozenset({100, 110, 122, 244, 44, 83, 86, 118, 128, 138, 139, 134, 135})
NAL_SLICE = 1
NAL_IDR = 5
NAL_SPS = 7
NAL_PPS = 8
#: nal_ref_idc of the skip pictures: each is the next one's reference, as a
#: POC-type-2 stream allows no two non-reference pictures in a row.
_REF_IDC = 2
_SLICE_TYPE_P_ALL = 5  # P, and every slice of the picture is P


class Unsupported(ValueError):
    """The stream's parameter sets use a feature a skip slice here cannot carry."""


def nal_units(annexb: bytes) -> list[bytes]:
    """The NAL units of an Annex B byte stream (start codes removed)."""
    units = []
    for part in annexb.split(b"\x00\x00\x01"):
        # A 4-byte start code leaves its leading zero on the unit before; no
        # NAL unit ends in a zero byte (its RBSP ends with a stop bit).
        unit = part.rstrip(b"\x00")
        if unit:
            units.append(unit)
    return units


def _header_units(extradata: bytes) -> list[bytes]:
    """The parameter-set NAL units of a stream header: Annex B (an encoder's
    global header) or an MP4 ``avcC`` record (a demuxed stream's)."""
    if not extradata or extradata[0] != 1:
        return nal_units(extradata)
    units, pos = [], 5
    for _ in range(2):  # the SPS list, then the PPS list
        count = extradata[pos] & (0x1F if not units else 0xFF)
        pos += 1
        for _ in range(count):
            n = int.from_bytes(extradata[pos:pos + 2], "big")
            units.append(extradata[pos + 2:pos + 2 + n])
            pos += 2 + n
        if pos >= len(extradata):
            break
    return units


def nal_types(annexb: bytes) -> list[int]:
    return [u[0] & 0x1F for u in nal_units(annexb)]


def _unescape(payload: bytes) -> bytes:
    """RBSP of a NAL payload: emulation-prevention bytes (00 00 03) removed."""
    return payload.replace(b"\x00\x00\x03", b"\x00\x00")


def _escape(rbsp: bytes) -> bytes:
    """A NAL payload from an RBSP: 03 after any two zero bytes followed by 00..03."""
    out = bytearray()
    zeros = 0
    for b in rbsp:
        if zeros >= 2 and b <= 3:
            out.append(3)
            zeros = 0
        out.append(b)
        zeros = zeros + 1 if b == 0 else 0
    return bytes(out)


class _Bits:
    """Reads fixed-width and Exp-Golomb fields, most significant bit first."""

    def __init__(self, rbsp: bytes) -> None:
        self._bits = "".join(f"{b:08b}" for b in rbsp)
        self._pos = 0

    def u(self, n: int) -> int:
        if self._pos + n > len(self._bits):
            raise Unsupported("parameter set ends early")
        v = int(self._bits[self._pos:self._pos + n], 2) if n else 0
        self._pos += n
        return v

    def ue(self) -> int:
        zeros = 0
        while self.u(1) == 0:
            zeros += 1
        return (1 << zeros) - 1 + self.u(zeros)

    def se(self) -> int:
        k = self.ue()
        return (k + 1) // 2 if k % 2 else -(k // 2)


class _BitWriter:
    def __init__(self) -> None:
        self._bits: list[str] = []

    def u(self, n: int, v: int) -> None:
        if n:
            self._bits.append(format(v, f"0{n}b"))

    def ue(self, v: int) -> None:
        code = format(v + 1, "b")
        self._bits.append("0" * (len(code) - 1) + code)

    def se(self, v: int) -> None:
        self.ue(2 * v - 1 if v > 0 else -2 * v)

    def rbsp(self) -> bytes:
        """The bits with rbsp_trailing_bits (a stop bit, zeros to a byte)."""
        s = "".join(self._bits) + "1"
        s += "0" * (-len(s) % 8)
        return bytes(int(s[i:i + 8], 2) for i in range(0, len(s), 8))


@dataclass(frozen=True)
class ParameterSets:
    """What a skip slice's header and data depend on, from one SPS and one PPS."""

    pps_id: int
    log2_max_frame_num: int
    macroblocks: int
    redundant_pic_cnt: bool
    deblocking_control: bool


def parse_parameter_sets(extradata: bytes) -> ParameterSets:
    """The SPS and PPS of a stream header (Annex B or ``avcC``)."""
    units = _header_units(extradata)
    sps = [u for u in units if u[0] & 0x1F == NAL_SPS]
    pps = [u for u in units if u[0] & 0x1F == NAL_PPS]
    if len(sps) != 1 or len(pps) != 1:
        raise Unsupported(f"{len(sps)} SPS and {len(pps)} PPS in the header, not one each")
    s = _Bits(_unescape(sps[0][1:]))
    profile = s.u(8)
    s.u(16)  # constraint flags, level
    sps_id = s.ue()
    if profile in _HIGH_PROFILES:
        if s.ue() == 3 and s.u(1):
            raise Unsupported("separate colour planes")
        s.ue()  # bit_depth_luma_minus8
        s.ue()  # bit_depth_chroma_minus8
        s.u(1)  # qpprime_y_zero_transform_bypass_flag
        if s.u(1):
            raise Unsupported("sequence scaling matrices")
    log2_max_frame_num = s.ue() + 4
    poc_type = s.ue()
    if poc_type != 2:  # 2: the order is frame_num's, nothing in the slice header
        raise Unsupported(f"picture order count type {poc_type}")
    if s.ue() < 1:
        raise Unsupported("no reference frames")
    s.u(1)  # gaps_in_frame_num_value_allowed_flag
    width_mbs = s.ue() + 1
    height_mbs = s.ue() + 1
    if not s.u(1):
        raise Unsupported("field coding")
    p = _Bits(_unescape(pps[0][1:]))
    pps_id = p.ue()
    if p.ue() != sps_id:
        raise Unsupported("the PPS names another SPS")
    if p.u(1):
        raise Unsupported("CABAC")
    p.u(1)  # bottom_field_pic_order_in_frame_present_flag: no POC is coded
    if p.ue() != 0:
        raise Unsupported("slice groups")
    p.ue()  # num_ref_idx_l0_default_active_minus1: a skipped macroblock uses index 0
    p.ue()  # num_ref_idx_l1_default_active_minus1
    if p.u(1):
        raise Unsupported("weighted prediction")
    p.u(2)  # weighted_bipred_idc
    p.se()  # pic_init_qp_minus26
    p.se()  # pic_init_qs_minus26
    p.se()  # chroma_qp_index_offset
    deblocking_control = bool(p.u(1))
    p.u(1)  # constrained_intra_pred_flag
    redundant_pic_cnt = bool(p.u(1))
    return ParameterSets(pps_id=pps_id, log2_max_frame_num=log2_max_frame_num,
                         macroblocks=width_mbs * height_mbs, redundant_pic_cnt=redundant_pic_cnt,
                         deblocking_control=deblocking_control)


class SkipPictures:
    """Access units that repeat the picture before them, counted from an IDR picture."""

    def __init__(self, params: ParameterSets) -> None:
        self.params = params
        self._made: dict[int, bytes] = {}

    def after_idr(self, k: int) -> bytes:
        """The Annex B access unit of the ``k``-th picture (k ≥ 1) after an IDR picture."""
        if k < 1:
            raise ValueError("a skip picture follows a picture: k >= 1")
        p = self.params
        # An IDR picture has frame_num 0; every picture after it here is a
        # reference picture, so frame_num counts them, wrapping as the standard
        # has it, and orders them (POC type 2).
        frame_num = k % (1 << p.log2_max_frame_num)
        unit = self._made.get(frame_num)
        if unit is None:
            unit = self._made[frame_num] = self._slice(frame_num)
        return unit

    def _slice(self, frame_num: int) -> bytes:
        p = self.params
        w = _BitWriter()
        w.ue(0)  # first_mb_in_slice
        w.ue(_SLICE_TYPE_P_ALL)
        w.ue(p.pps_id)
        w.u(p.log2_max_frame_num, frame_num)
        if p.redundant_pic_cnt:
            w.ue(0)  # the primary coded picture
        w.u(1, 0)  # num_ref_idx_active_override_flag
        w.u(1, 0)  # ref_pic_list_modification_flag_l0
        w.u(1, 0)  # adaptive_ref_pic_marking_mode_flag: sliding window
        w.se(0)  # slice_qp_delta: no residual is coded
        if p.deblocking_control:
            w.ue(1)  # disable_deblocking_filter_idc: nothing to filter in a copy
        w.ue(p.macroblocks)  # mb_skip_run: every macroblock
        header = bytes([(_REF_IDC << 5) | NAL_SLICE])
        return b"\x00\x00\x00\x01" + header + _escape(w.rbsp())
