/* The receive fast path's datagram walk (and the send path's CRCs), in C (optional: codec.py's Python walk is the
 * reference and the fallback; tests/test_fastwalk.py holds the two to the same results).
 *
 * A station flying hundreds of vehicles receives ~50 LOCAL_POSITION_NED a second from each;
 * in Python each costs a few microseconds of header arithmetic, CRC calls, a struct unpack and
 * a tuple before its six numbers reach the position table. Here a whole datagram is split by
 * its MAVLink 2 headers, every frame CRC-checked and counted against its sender's sequence
 * (the same rules as PeerCodec._account), the finite check of LOCAL_POSITION_NED and ATTITUDE
 * done, and each position of a vehicle with a sink on this peer written straight into its
 * row of the table. Everything else comes back as (start, end) for Python to decode and
 * dispatch, in order. From the first byte that does not start a whole, good frame on, the
 * rest is Python's (pymavlink resynchronises and counts the damage).
 *
 * MAVLink knowledge only; nothing of formations.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MSG_ATTITUDE 30
#define MSG_LOCAL_POSITION_NED 32
#define TABLE_COLS 8

static uint16_t crc_accumulate(const uint8_t *p, Py_ssize_t n, uint16_t crc)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        uint8_t tmp = p[i] ^ (uint8_t)(crc & 0xff);
        tmp ^= (uint8_t)(tmp << 4);
        crc = (uint16_t)((crc >> 8) ^ ((uint16_t)tmp << 8) ^ ((uint16_t)tmp << 3) ^ (tmp >> 4));
    }
    return crc;
}

static float le_float(const uint8_t *p)
{
    float f;
    memcpy(&f, p, 4);   /* x86 and ARM are little-endian, as MAVLink is */
    return f;
}

/* PeerCodec.follow: a refused frame that is the next of a known sender's sequence moves the
 * sequence on to it (any other number is ignored). */
static int follow(PyObject *senders, int sysid, int compid, int seq)
{
    PyObject *key = PyLong_FromLong((long)(sysid << 8 | compid));
    if (key == NULL)
        return -1;
    PyObject *st = PyDict_GetItemWithError(senders, key);   /* borrowed */
    Py_DECREF(key);
    if (st == NULL)
        return PyErr_Occurred() ? -1 : 0;
    if (!PyList_Check(st) || PyList_GET_SIZE(st) != 3) {
        PyErr_SetString(PyExc_TypeError, "sender state must be a list of three ints");
        return -1;
    }
    long last = PyLong_AsLong(PyList_GET_ITEM(st, 0));
    if (last == -1 && PyErr_Occurred())
        return -1;
    if (seq != ((last + 1) & 0xFF))
        return 0;
    PyObject *v = PyLong_FromLong(seq);
    if (v == NULL)
        return -1;
    PyList_SetItem(st, 0, v);
    return 0;
}

/* PeerCodec._account: [last sequence, packets in the window, backward jumps in the window]. */
static int account(PyObject *senders, PyObject *interleaved, int sysid, int compid, int seq,
                   long *lost)
{
    PyObject *key = PyLong_FromLong((long)(sysid << 8 | compid));
    if (key == NULL)
        return -1;
    PyObject *st = PyDict_GetItemWithError(senders, key);
    if (st == NULL) {
        Py_DECREF(key);
        if (PyErr_Occurred())
            return -1;
        PyObject *fresh = Py_BuildValue("[iii]", seq, 1, 0);
        if (fresh == NULL)
            return -1;
        key = PyLong_FromLong((long)(sysid << 8 | compid));
        if (key == NULL) {
            Py_DECREF(fresh);
            return -1;
        }
        int rc = PyDict_SetItem(senders, key, fresh);
        Py_DECREF(key);
        Py_DECREF(fresh);
        return rc;
    }
    Py_DECREF(key);
    if (!PyList_Check(st) || PyList_GET_SIZE(st) != 3) {
        PyErr_SetString(PyExc_TypeError, "sender state must be a list of three ints");
        return -1;
    }
    long last = PyLong_AsLong(PyList_GET_ITEM(st, 0));
    long n = PyLong_AsLong(PyList_GET_ITEM(st, 1));
    long back = PyLong_AsLong(PyList_GET_ITEM(st, 2));
    if (PyErr_Occurred())
        return -1;
    long gap = (seq - last - 1) & 0xFF;
    if (gap < 128)      /* a larger "gap" is a reordering or a restart, not loss */
        *lost += gap;
    else
        back += 1;
    last = seq;
    n += 1;
    if (n >= 64) {
        if (back >= 16) {
            PyObject *who = Py_BuildValue("(ii)", sysid, compid);
            if (who == NULL || PySet_Add(interleaved, who) < 0) {
                Py_XDECREF(who);
                return -1;
            }
            Py_DECREF(who);
        }
        n = back = 0;
    }
    PyObject *v;
    if ((v = PyLong_FromLong(last)) == NULL)
        return -1;
    PyList_SetItem(st, 0, v);
    if ((v = PyLong_FromLong(n)) == NULL)
        return -1;
    PyList_SetItem(st, 1, v);
    if ((v = PyLong_FromLong(back)) == NULL)
        return -1;
    PyList_SetItem(st, 2, v);
    return 0;
}

static int append_pair(PyObject *list, Py_ssize_t a, Py_ssize_t b)
{
    PyObject *t = Py_BuildValue("(nn)", a, b);
    if (t == NULL)
        return -1;
    int rc = PyList_Append(list, t);
    Py_DECREF(t);
    return rc;
}

static int append_int(PyObject *list, long v)
{
    PyObject *i = PyLong_FromLong(v);
    if (i == NULL)
        return -1;
    int rc = PyList_Append(list, i);
    Py_DECREF(i);
    return rc;
}

PyDoc_STRVAR(walk_doc,
"walk(data, crc_extra, senders, interleaved, rows, compids, table, counts, own, now,\n"
"     repeatable, last[, kept])\n"
"-> (stop, others, written, repeats, same, received, lost, invalid)\n\n"
"data: one datagram. crc_extra: 65536 little-endian uint16, CRC extra + 1 per message id\n"
"(0: unknown). senders, interleaved: the codec's sequence state (dict, set), updated.\n"
"rows: 256 int32, the table row of each sysid whose positions this peer writes (-1: none);\n"
"compids: 256 uint8, the component they must come from. table: float64 (n, 8) C-contiguous\n"
"writable; counts: int64 (n) writable. own: sysid << 8 | compid of the station (its echoes\n"
"are counted and skipped). now: the receive time written in column 7. repeatable: 256\n"
"bytes, non-zero for the message ids (< 256) whose frames equal to their sender's last are\n"
"only reported; last: sysid << 16 | compid << 8 | msgid -> that last payload (updated).\n"
"Returns where the walk stopped (len(data) when every byte was a good frame), the other\n"
"frames as (start, end) in order, the sysids whose rows were written, the sysids whose\n"
"earlier sample of this datagram a later one replaced, the keys of the repeated frames, and\n"
"the counts of frames accepted, packets lost and frames dropped for a NaN/inf. kept (a list,\n"
"optional): (start, end) of every accepted frame not the station's own is appended, in order\n"
"(what a flight log records).");

static PyObject *walk(PyObject *self, PyObject *args)
{
    Py_buffer data, extra, rows_b, comp_b, table_b, counts_b, same_b;
    PyObject *senders, *interleaved, *last, *kept = Py_None;
    long own;
    double now;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*O!O!y*y*w*w*ldy*O!|O", &data, &extra, &PyDict_Type,
                          &senders, &PySet_Type, &interleaved, &rows_b, &comp_b, &table_b,
                          &counts_b, &own, &now, &same_b, &PyDict_Type, &last, &kept))
        return NULL;
    PyObject *result = NULL, *others = NULL, *written = NULL, *repeats = NULL, *same = NULL;
    if (kept != Py_None && !PyList_Check(kept)) {
        PyErr_SetString(PyExc_TypeError, "walk: kept must be a list");
        goto done;
    }
    if (extra.len != 65536 * 2 || rows_b.len != 256 * 4 || comp_b.len != 256 ||
        same_b.len != 256 ||
        table_b.len % (TABLE_COLS * 8) != 0 ||
        counts_b.len != (table_b.len / (TABLE_COLS * 8)) * 8) {
        PyErr_SetString(PyExc_ValueError, "walk: a table of the wrong size");
        goto done;
    }
    others = PyList_New(0);
    written = PyList_New(0);
    repeats = PyList_New(0);
    same = PyList_New(0);
    if (others == NULL || written == NULL || repeats == NULL || same == NULL)
        goto done;
    const uint8_t *repeatable = (const uint8_t *)same_b.buf;

    const uint8_t *d = (const uint8_t *)data.buf;
    const Py_ssize_t n = data.len;
    const uint8_t *ex = (const uint8_t *)extra.buf;
    const int32_t *rows = (const int32_t *)rows_b.buf;
    const uint8_t *compids = (const uint8_t *)comp_b.buf;
    double *table = (double *)table_b.buf;
    int64_t *counts = (int64_t *)counts_b.buf;
    const Py_ssize_t nrows = counts_b.len / 8;
    uint8_t seen[256];
    memset(seen, 0, sizeof seen);
    long received = 0, lost = 0, invalid = 0;
    Py_ssize_t o = 0;
    while (o < n) {
        if (n - o < 12 || d[o] != 0xFD || (d[o + 2] & 0xFE))
            break;
        const Py_ssize_t plen = d[o + 1];
        const Py_ssize_t end = o + 12 + plen + ((d[o + 2] & 1) ? 13 : 0);
        const uint32_t msgid = (uint32_t)d[o + 7] | (uint32_t)d[o + 8] << 8
                               | (uint32_t)d[o + 9] << 16;
        if (end > n || msgid >= 65536)
            break;
        const uint16_t e = (uint16_t)(ex[2 * msgid] | ex[2 * msgid + 1] << 8);
        if (e == 0)
            break;      /* a message id the dialect lacks: pymavlink's to judge */
        const Py_ssize_t crc_at = o + 10 + plen;
        uint16_t crc = crc_accumulate(d + o + 1, crc_at - (o + 1), 0xFFFF);
        const uint8_t extra_byte = (uint8_t)(e - 1);
        crc = crc_accumulate(&extra_byte, 1, crc);
        if (crc != (uint16_t)(d[crc_at] | d[crc_at + 1] << 8))
            break;
        const int sysid = d[o + 5], compid = d[o + 6], seq = d[o + 4];
        if (msgid == MSG_LOCAL_POSITION_NED || msgid == MSG_ATTITUDE) {
            /* 28 bytes: time_boot_ms, six floats; MAVLink 2 strips trailing zeros */
            uint8_t p[28];
            memset(p, 0, sizeof p);
            memcpy(p, d + o + 10, plen < 28 ? (size_t)plen : 28);
            float f[6];
            int finite = 1;
            for (int i = 0; i < 6; i++) {
                f[i] = le_float(p + 4 + 4 * i);
                finite &= isfinite(f[i]) != 0;
            }
            if (!finite) {
                invalid += 1;
                if (follow(senders, sysid, compid, seq) < 0)
                    goto done;
                o = end;
                continue;
            }
            if (account(senders, interleaved, sysid, compid, seq, &lost) < 0)
                goto done;
            received += 1;
            if ((long)(sysid << 8 | compid) == own) {
                o = end;
                continue;   /* our own packets echoed by a broadcast or a router */
            }
            if (kept != Py_None && append_pair(kept, o, end) < 0)
                goto done;
            const int32_t row = rows[sysid];
            if (msgid == MSG_LOCAL_POSITION_NED && row >= 0 && compids[sysid] == compid) {
                if (row >= nrows) {
                    PyErr_SetString(PyExc_IndexError, "walk: a row past the table");
                    goto done;
                }
                double *r = table + (Py_ssize_t)row * TABLE_COLS;
                uint32_t t;
                memcpy(&t, p, 4);
                for (int i = 0; i < 6; i++)
                    r[i] = (double)f[i];
                r[6] = (double)t;
                r[7] = now;
                if (seen[sysid]) {
                    if (append_int(repeats, sysid) < 0)
                        goto done;
                } else {
                    seen[sysid] = 1;
                    counts[row] += 1;
                    if (append_int(written, sysid) < 0)
                        goto done;
                }
                o = end;
                continue;
            }
        } else {
            if (account(senders, interleaved, sysid, compid, seq, &lost) < 0)
                goto done;
            received += 1;
            if ((long)(sysid << 8 | compid) == own) {
                o = end;
                continue;
            }
            if (kept != Py_None && append_pair(kept, o, end) < 0)
                goto done;
            if (msgid < 256 && repeatable[msgid]) {
                /* the same payload as this sender's last of this message: only its time
                 * is news (Python hands on the message it decoded last time) */
                const long key = (long)(sysid << 16 | compid << 8 | (int)msgid);
                PyObject *k = PyLong_FromLong(key);
                if (k == NULL)
                    goto done;
                PyObject *prev = PyDict_GetItemWithError(last, k);   /* borrowed */
                if (prev == NULL && PyErr_Occurred()) {
                    Py_DECREF(k);
                    goto done;
                }
                if (prev != NULL && PyBytes_Check(prev) && PyBytes_GET_SIZE(prev) == plen
                        && memcmp(PyBytes_AS_STRING(prev), d + o + 10, (size_t)plen) == 0) {
                    Py_DECREF(k);
                    if (append_int(same, key) < 0)
                        goto done;
                    o = end;
                    continue;
                }
                PyObject *payload = PyBytes_FromStringAndSize((const char *)d + o + 10, plen);
                if (payload == NULL || PyDict_SetItem(last, k, payload) < 0) {
                    Py_XDECREF(payload);
                    Py_DECREF(k);
                    goto done;
                }
                Py_DECREF(payload);
                Py_DECREF(k);
            }
        }
        if (append_pair(others, o, end) < 0)
            goto done;
        o = end;
    }
    result = Py_BuildValue("(nOOOOlll)", o, others, written, repeats, same, received, lost,
                           invalid);
done:
    Py_XDECREF(others);
    Py_XDECREF(written);
    Py_XDECREF(repeats);
    Py_XDECREF(same);
    PyBuffer_Release(&data);
    PyBuffer_Release(&extra);
    PyBuffer_Release(&rows_b);
    PyBuffer_Release(&comp_b);
    PyBuffer_Release(&table_b);
    PyBuffer_Release(&counts_b);
    PyBuffer_Release(&same_b);
    return result;
}

PyDoc_STRVAR(stamp_crcs_doc,
"stamp_crcs(frames, size, extra)\n\n"
"frames: a writable buffer of whole frames of ``size`` bytes each, back to back (unsigned\n"
"MAVLink 2, the CRC in the last two bytes); each frame's CRC is computed over its bytes 1 to\n"
"size - 2 and ``extra`` (the message's CRC extra) and written in place.");

static PyObject *stamp_crcs(PyObject *self, PyObject *args)
{
    Py_buffer frames;
    Py_ssize_t size;
    int extra;
    (void)self;
    if (!PyArg_ParseTuple(args, "w*ni", &frames, &size, &extra))
        return NULL;
    if (size < 12 || frames.len % size != 0 || extra < 0 || extra > 255) {
        PyBuffer_Release(&frames);
        PyErr_SetString(PyExc_ValueError, "stamp_crcs: frames are not whole frames of that size");
        return NULL;
    }
    uint8_t *d = (uint8_t *)frames.buf;
    const uint8_t e = (uint8_t)extra;
    for (Py_ssize_t o = 0; o < frames.len; o += size) {
        uint16_t crc = crc_accumulate(d + o + 1, size - 3, 0xFFFF);
        crc = crc_accumulate(&e, 1, crc);
        d[o + size - 2] = (uint8_t)(crc & 0xff);
        d[o + size - 1] = (uint8_t)(crc >> 8);
    }
    PyBuffer_Release(&frames);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"walk", walk, METH_VARARGS, walk_doc},
    {"stamp_crcs", stamp_crcs, METH_VARARGS, stamp_crcs_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_fastwalk",
    "The receive fast path's datagram walk in C (see codec.py).", -1, methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__fastwalk(void)
{
    return PyModule_Create(&module);
}
