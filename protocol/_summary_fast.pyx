# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Compiled fast path of ``protocol.codec.decode`` for a well-formed StateSummary.

A summary arrives alone every 0.5 s and meets cold caches, where each interpreted
operation of a Python decoder costs microseconds: parse, checks and arrays took ~150 µs
of Python there. This does the same in one C call: it reads the protobuf wire format
of exactly the layout ``protocol/proto/messages.proto`` gives StateSummary (fields 1-12,
12 the session epoch, absent in versions 2 and 3 and then 0; the Covariance submessage's fields 1-4, each at most once, with its declared wire type),
checks every length, finiteness and std >= 0, and builds the dataclass with one
writable array per field.

It only ever answers "this is the message" or "ask the reference": anything it does
not take (another schema version, unknown or repeated fields, a uint32 varint beyond
32 bits, invalid UTF-8, a length or value the field decoder would refuse, ...) returns
None and the caller runs upb's parse and the field-by-field decoder, which accepts it
the same way or raises the ProtocolError naming the field. tests/unit/test_protocol_codec.py
checks the two agree. Little-endian hosts only (the caller's choice): arrays are copied
as the wire's bytes.
"""
from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize, PyBytes_GET_SIZE
from cpython.unicode cimport PyUnicode_DecodeUTF8
from libc.math cimport isfinite
from libc.stdint cimport int64_t, uint64_t
from libc.string cimport memcpy

cimport numpy as cnp

cnp.import_array()

cdef enum:
    TOP = 12  # StateSummary fields 1..12 (crc32 = 1000 is the trailer the caller checked)
    COV = 4   # Covariance fields 1..4
    VARINT = 0
    LEN = 2

# Wire type per field number, index 0 unused.
cdef int TOP_WIRE[TOP + 1]
TOP_WIRE[:] = [-1, VARINT, LEN, VARINT, VARINT, LEN, LEN, LEN, LEN, LEN, LEN, LEN, VARINT]
cdef int COV_WIRE[COV + 1]
COV_WIRE[:] = [-1, VARINT, LEN, LEN, VARINT]


cdef inline int _varint(const unsigned char* b, Py_ssize_t* i, Py_ssize_t end, uint64_t* out) noexcept:
    """Read one varint at b[i[0]] (advancing i); -1 if truncated or beyond 64 bits."""
    cdef uint64_t v = 0
    cdef int shift = 0
    cdef unsigned char c
    while True:
        if i[0] >= end:
            return -1
        c = b[i[0]]
        i[0] += 1
        if shift == 63 and c > 1:
            return -1
        v |= (<uint64_t>(c & 0x7F)) << shift
        if not c & 0x80:
            out[0] = v
            return 0
        shift += 7
        if shift > 63:
            return -1


cdef int _scan(const unsigned char* b, Py_ssize_t i, Py_ssize_t end, int nmax, const int* wire,
               int* seen, uint64_t* val, Py_ssize_t* off) noexcept:
    """Fields of one message in b[i:end]: seen[f] = 1, val[f] = the varint (or the length
    of a LEN field, whose bytes start at off[f]). -1 for anything but known fields once each."""
    cdef uint64_t tag, v
    cdef int f
    while i < end:
        if _varint(b, &i, end, &tag) < 0:
            return -1
        f = <int>(tag >> 3) if tag >> 3 <= <uint64_t>nmax else 0
        if f == 0 or seen[f] or <int>(tag & 7) != wire[f]:
            return -1
        if _varint(b, &i, end, &v) < 0:
            return -1
        seen[f] = 1
        val[f] = v
        if wire[f] == LEN:
            if v > <uint64_t>(end - i):
                return -1
            off[f] = i
            i += <Py_ssize_t>v
    return 0


cdef inline bint _finite(const unsigned char* p, Py_ssize_t count, int width) noexcept:
    """True if none of the ``count`` floats of ``width`` bytes (8 or 4) at p is inf or NaN."""
    cdef double x
    cdef float y
    cdef Py_ssize_t k
    for k in range(count):
        if width == 8:
            memcpy(&x, p + 8 * k, 8)
        else:
            memcpy(&y, p + 4 * k, 4)
            x = y
        if not isfinite(x):
            return False
    return True


cdef inline object _array(const unsigned char* src, int ndim, cnp.npy_intp rows, cnp.npy_intp cols, int typenum):
    """A new C-contiguous (rows,) or (rows, cols) array holding a copy of src's bytes."""
    cdef cnp.npy_intp dims[2]
    dims[0] = rows
    dims[1] = cols
    cdef cnp.ndarray a = cnp.PyArray_EMPTY(ndim, dims, typenum, 0)
    memcpy(cnp.PyArray_DATA(a), src, <size_t>cnp.PyArray_NBYTES(a))
    return a


def decode_state_summary(bytes data, Py_ssize_t end, uint64_t version, cls, factor_cls):
    """StateSummary from ``data[:end]`` (the protobuf body, CRC already checked) if it
    carries schema ``version``, or None.

    cls: codec.StateSummary (filled through its __dict__, as codec's decoders do);
    factor_cls: codec._CovFactor, given (n, std bytes, tri bytes, bits).
    """
    cdef const unsigned char* b = <const unsigned char*>PyBytes_AS_STRING(data)
    if end < 0 or end > PyBytes_GET_SIZE(data):
        return None
    cdef int seen[TOP + 1]
    cdef uint64_t val[TOP + 1]
    cdef Py_ssize_t off[TOP + 1]
    cdef int cseen[COV + 1]
    cdef uint64_t cval[COV + 1]
    cdef Py_ssize_t coff[COV + 1]
    cdef int f
    for f in range(TOP + 1):
        seen[f] = 0
        val[f] = 0
        off[f] = 0
    for f in range(COV + 1):
        cseen[f] = 0
        cval[f] = 0
        coff[f] = 0
    if _scan(b, 0, end, TOP, TOP_WIRE, seen, val, off) < 0 or not seen[11]:
        return None
    if _scan(b, off[11], off[11] + <Py_ssize_t>val[11], COV, COV_WIRE, cseen, cval, coff) < 0:
        return None
    # uint32 fields: upb keeps the low 32 bits of a longer varint; leave that to it.
    if val[1] != version or cval[1] >> 32 or cval[4] >> 32:
        return None
    cdef Py_ssize_t t_n = <Py_ssize_t>val[6], ids_n = <Py_ssize_t>val[9]
    if t_n & 7 or ids_n & 7:
        return None
    cdef Py_ssize_t K = t_n >> 3, S = ids_n >> 3
    cdef Py_ssize_t n = 15 + 6 * K + 3 * S
    cdef uint64_t bits = cval[4]
    if (n > 4096 or <Py_ssize_t>cval[1] != n or (bits != 32 and bits != 64)
            or <Py_ssize_t>cval[3] != <Py_ssize_t>(bits >> 3) * n * (n + 1) // 2
            or <Py_ssize_t>val[5] != 128 or <Py_ssize_t>val[7] != 32 * K or <Py_ssize_t>val[8] != 24 * K
            or <Py_ssize_t>val[10] != 24 * S or <Py_ssize_t>cval[2] != 8 * n):
        return None
    cdef const unsigned char* sd = b + coff[2]
    cdef const unsigned char* tri = b + coff[3]
    cdef Py_ssize_t k, ntri = n * (n + 1) // 2
    cdef double x
    if not (_finite(b + off[5], 16, 8) and _finite(b + off[7], 4 * K, 8) and _finite(b + off[8], 3 * K, 8)
            and _finite(b + off[10], 3 * S, 8)):
        return None
    for k in range(n):
        memcpy(&x, sd + 8 * k, 8)
        if not (isfinite(x) and x >= 0.0):
            return None
    if not _finite(tri, ntri, <int>(bits >> 3)):
        return None
    try:
        agent_id = PyUnicode_DecodeUTF8(<const char*>(b + off[2]), <Py_ssize_t>val[2], NULL)
    except UnicodeDecodeError:
        return None
    # Clone times: int ns -> float s, the same IEEE product as codec._s (t_ns * 1e-9).
    cdef cnp.npy_intp dims[1]
    dims[0] = K
    cdef cnp.ndarray clone_t = cnp.PyArray_EMPTY(1, dims, cnp.NPY_FLOAT64, 0)
    cdef double* ct = <double*>cnp.PyArray_DATA(clone_t)
    cdef int64_t ns
    for k in range(K):
        memcpy(&ns, b + off[6] + 8 * k, 8)
        ct[k] = <double>ns * 1e-9
    msg = cls.__new__(cls)
    d = msg.__dict__
    d["agent_id"] = agent_id
    d["seq"] = val[3]
    d["t"] = <double>(<int64_t>val[4]) * 1e-9
    d["imu_state"] = _array(b + off[5], 1, 16, 0, cnp.NPY_FLOAT64)
    d["clone_t"] = clone_t
    d["clone_q_ItoG"] = _array(b + off[7], 2, K, 4, cnp.NPY_FLOAT64)
    d["clone_p_IinG"] = _array(b + off[8], 2, K, 3, cnp.NPY_FLOAT64)
    d["slam_ids"] = _array(b + off[9], 1, S, 0, cnp.NPY_INT64)
    d["slam_p_FinG"] = _array(b + off[10], 2, S, 3, cnp.NPY_FLOAT64)
    d["epoch"] = val[12]
    d["covariance"] = factor_cls(n, PyBytes_FromStringAndSize(<const char*>sd, 8 * n),
                                 PyBytes_FromStringAndSize(<const char*>tri, cval[3]), bits)
    return msg
