/* The motor group's cycle compiled: decode the wheels' feedback frames, encode and send their torque frames.
 *
 * Optional, like firmware_py/_kernels.c: drivers/compiled.py imports this module when it was built and
 * drivers/motor_group.py runs its pure-Python cycle otherwise. The Python stays the reference:
 * MotorGroup.collect / handle / send_torques with the protocols' decode and torque_messages (drivers/dji.py,
 * drivers/odrive.py). tests/test_codec.py holds this module to them bit for bit on random frame sequences:
 * the feedback arrays, the protocols' unwrapping state, the counters and the bytes of every frame sent.
 *
 * One GroupCore per MotorGroup. It holds the group's feedback arrays (bound once, as buffers) and the
 * protocol's own lookup tables and state lists (the same objects: the Python decode and this one can take
 * turns on the same state), from the tuple the protocol's ``compiled_codec()`` returns. It does what the Python
 * does in the same order, one IEEE operation at a time (-ffp-contract=off, pyproject.toml). It allocates
 * nothing but float objects (CPython's free list, as the Python does): the timeout passed to ``recv`` and the
 * floats written into the protocol's state lists.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define MAX_WHEELS 8
#define KIND_ODRIVE 0
#define KIND_DJI 1

/* reject codes (drivers/protocol.py) */
#define REJECT_UNKNOWN_ID (-1)
#define REJECT_NODE (-2)
#define REJECT_DLC (-3)
#define REJECT_VALUE (-4)
#define REJECT_FRAME_TYPE (-5)
#define N_REASONS 6

static PyObject *s_is_extended_id, *s_is_remote_frame, *s_is_error_frame, *s_is_fd, *s_arbitration_id, *s_data,
    *s_dlc, *s_timestamp;

static int intern_names(void)
{
#define I(var, text) if ((var = PyUnicode_InternFromString(text)) == NULL) return -1
    I(s_is_extended_id, "is_extended_id"); I(s_is_remote_frame, "is_remote_frame");
    I(s_is_error_frame, "is_error_frame"); I(s_is_fd, "is_fd"); I(s_arbitration_id, "arbitration_id");
    I(s_data, "data"); I(s_dlc, "dlc"); I(s_timestamp, "timestamp");
#undef I
    return 0;
}

/* ---- feedback arrays (drivers/wheel.py, WheelFeedback) -------------------------------------------------- */

enum { F_MOTOR_POS, F_MOTOR_VEL, F_MOTOR_TORQUE, F_TEMPERATURE, F_ANGLE, F_SPEED, F_TORQUE, F_STAMP, F_RX_TIME,
       F_MOTION_COUNT, F_STATUS_STAMP, F_STATUS_COUNT, N_F64 };
static const char *const f64_names[N_F64] = {"motor_pos", "motor_vel", "motor_torque", "temperature", "angle",
    "speed", "torque", "stamp", "rx_time", "motion_count", "status_stamp", "status_count"};

typedef struct {
    PyObject_HEAD
    int kind;
    Py_ssize_t n;
    Py_buffer views[N_F64 + 3]; /* the float64 arrays, then fresh (bool), axis_state, axis_error (int64) */
    double *f[N_F64];
    unsigned char *fresh;
    int64_t *axis_state, *axis_error;
    /* the group's per-wheel conversion (drivers/motor_group.py) */
    double speed_scale[MAX_WHEELS], torque_scale[MAX_WHEELS], inv_torque_scale[MAX_WHEELS];
    PyObject *seen_count; /* the group's list: motion_count at the last conversion, per wheel */
    PyObject *clock;      /* the group's clock: feedback.rx_time */
    /* the protocol's tables and state (its own objects) */
    PyObject *index, *index2, *limit;                 /* dict id -> wheel; odrive: heartbeat dict; list */
    PyObject *count, *prev_raw, *prev_rpm, *prev_t;   /* dji: unwrapping state, lists of floats */
    PyObject *torque_constant;                        /* dji: list */
    PyObject *tx_msgs;                                /* the protocol's torque frames (list of Message) */
    PyObject *tx_data;                                /* their data (list of bytearray, per wheel) */
    Py_ssize_t tx_offset[MAX_WHEELS];                 /* byte offset of each wheel's field in its frame */
    double raw_per_Nm[MAX_WHEELS], Nm_per_raw[MAX_WHEELS];
    int speed_aided;
    double c[12]; /* protocol constants (see GroupCore_init) */
    long ic[4];
    PyObject *can_error; /* can.CanError: a send that raises it counts as dropped */
    PyObject *reject_counts; /* the group's list of floats, per reason */
    PyObject *on_reject;     /* None or a callable (msg, code) */
    double rx, rejected, tx, dropped;
} GroupCore;

static int bind(GroupCore *self, PyObject *fb, int k, const char *name, char kind, Py_ssize_t itemsize)
{
    PyObject *a = PyObject_GetAttrString(fb, name);
    if (a == NULL) {
        return -1;
    }
    Py_buffer *v = &self->views[k];
    int rc = PyObject_GetBuffer(a, v, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE);
    Py_DECREF(a);
    if (rc < 0) {
        v->obj = NULL;
        return -1;
    }
    const char *fmt = v->format ? v->format : "";
    int ok = v->ndim == 1 && v->shape[0] == self->n && v->itemsize == itemsize &&
             (kind == 'd' ? strcmp(fmt, "d") == 0 : kind == '?' ? strcmp(fmt, "?") == 0
                          : (strcmp(fmt, "l") == 0 || strcmp(fmt, "q") == 0));
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "GroupCore: feedback.%s must be a 1-d array of %zd (format %c)", name,
                     self->n, kind);
        PyBuffer_Release(v);
        v->obj = NULL;
        return -1;
    }
    return 0;
}

static void GroupCore_dealloc(GroupCore *self)
{
    for (int k = 0; k < N_F64 + 3; k++) {
        if (self->views[k].obj) PyBuffer_Release(&self->views[k]);
    }
    Py_XDECREF(self->seen_count); Py_XDECREF(self->clock); Py_XDECREF(self->index); Py_XDECREF(self->index2);
    Py_XDECREF(self->limit); Py_XDECREF(self->count); Py_XDECREF(self->prev_raw); Py_XDECREF(self->prev_rpm);
    Py_XDECREF(self->prev_t); Py_XDECREF(self->torque_constant); Py_XDECREF(self->tx_msgs);
    Py_XDECREF(self->tx_data); Py_XDECREF(self->can_error); Py_XDECREF(self->reject_counts);
    Py_XDECREF(self->on_reject);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int float_list(PyObject *o, Py_ssize_t n, const char *what)
{
    if (!PyList_CheckExact(o) || PyList_GET_SIZE(o) != n) {
        PyErr_Format(PyExc_TypeError, "GroupCore: %s must be a list of %zd", what, n);
        return -1;
    }
    return 0;
}

static int read_floats(PyObject *seq, double *out, Py_ssize_t n, const char *what)
{
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast == NULL) {
        return -1;
    }
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        Py_DECREF(fast);
        PyErr_Format(PyExc_ValueError, "GroupCore: %s must have %zd items", what, n);
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(fast, i));
    }
    Py_DECREF(fast);
    return PyErr_Occurred() ? -1 : 0;
}

#define HOLD(dst, src) do { Py_INCREF(src); dst = (src); } while (0)

/* GroupCore(codec, feedback, speed_scale, torque_scale, seen_count, clock, reject_counts, can_error)
 *
 * codec: the protocol's compiled_codec() tuple, its first item the kind —
 *   odrive: (0, encoder_index, heartbeat_index, vel_limit, tx_msgs, tx_data, POS_LIMIT_REV, 2 pi, FLOAT32_MAX,
 *            CMD_MASK, HEARTBEAT, GET_ENCODER_ESTIMATES)
 *   dji:    (1, index, rpm_limit, count, prev_raw, prev_rpm, prev_t, torque_constant, tx_msgs, slots,
 *            speed_aided_unwrap, full_scale_f, A_per_raw, raw_limit, ANGLE_COUNTS, TURN, HALF_TURN,
 *            SPEED_AIDED_MAX_GAP_S, RAD_PER_COUNT, RAD_S_PER_RPM, feedback id low, feedback id high)
 *   with slots a list of (data, offset, raw_per_Nm, Nm_per_raw) per wheel. */
static int GroupCore_init(GroupCore *self, PyObject *args, PyObject *kwds)
{
    (void)kwds;
    PyObject *codec, *fb, *ss, *ts, *seen, *clock, *rc, *err;
    if (!PyArg_ParseTuple(args, "O!OOOOOOO", &PyTuple_Type, &codec, &fb, &ss, &ts, &seen, &clock, &rc, &err)) {
        return -1;
    }
    PyObject *nobj = PyObject_GetAttrString(fb, "n");
    if (nobj == NULL) {
        return -1;
    }
    self->n = PyLong_AsSsize_t(nobj);
    Py_DECREF(nobj);
    if (self->n < 1 || self->n > MAX_WHEELS) {
        PyErr_Format(PyExc_ValueError, "GroupCore: 1..%d wheels", MAX_WHEELS);
        return -1;
    }
    Py_ssize_t n = self->n;
    for (int k = 0; k < N_F64; k++) {
        if (bind(self, fb, k, f64_names[k], 'd', 8) < 0) return -1;
        self->f[k] = (double *)self->views[k].buf;
    }
    if (bind(self, fb, N_F64, "fresh", '?', 1) < 0 || bind(self, fb, N_F64 + 1, "axis_state", 'q', 8) < 0 ||
        bind(self, fb, N_F64 + 2, "axis_error", 'q', 8) < 0) {
        return -1;
    }
    self->fresh = (unsigned char *)self->views[N_F64].buf;
    self->axis_state = (int64_t *)self->views[N_F64 + 1].buf;
    self->axis_error = (int64_t *)self->views[N_F64 + 2].buf;
    if (read_floats(ss, self->speed_scale, n, "speed_scale") < 0 ||
        read_floats(ts, self->torque_scale, n, "torque_scale") < 0 || float_list(seen, n, "seen_count") < 0 ||
        float_list(rc, N_REASONS, "reject_counts") < 0) {
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        self->inv_torque_scale[i] = 1.0 / self->torque_scale[i]; /* as MotorGroup._inv_torque_scale */
    }
    HOLD(self->seen_count, seen); HOLD(self->clock, clock); HOLD(self->reject_counts, rc);
    HOLD(self->can_error, err); HOLD(self->on_reject, Py_None);

    Py_ssize_t m = PyTuple_GET_SIZE(codec);
    if (m < 1) goto bad;
    self->kind = (int)PyLong_AsLong(PyTuple_GET_ITEM(codec, 0));
#define ITEM(k) PyTuple_GET_ITEM(codec, k)
#define D(k) PyFloat_AsDouble(ITEM(k))
    if (self->kind == KIND_ODRIVE) {
        if (m != 12 || !PyDict_CheckExact(ITEM(1)) || !PyDict_CheckExact(ITEM(2)) ||
            float_list(ITEM(3), n, "vel_limit") < 0 || !PyList_CheckExact(ITEM(4)) ||
            PyList_GET_SIZE(ITEM(4)) != n || float_list(ITEM(5), n, "tx_data") < 0) {
            goto bad;
        }
        HOLD(self->index, ITEM(1)); HOLD(self->index2, ITEM(2)); HOLD(self->limit, ITEM(3));
        HOLD(self->tx_msgs, ITEM(4)); HOLD(self->tx_data, ITEM(5));
        self->c[0] = D(6); self->c[1] = D(7); self->c[2] = D(8);
        self->ic[0] = PyLong_AsLong(ITEM(9)); self->ic[1] = PyLong_AsLong(ITEM(10));
        self->ic[2] = PyLong_AsLong(ITEM(11));
        for (Py_ssize_t i = 0; i < n; i++) {
            if (!PyByteArray_CheckExact(PyList_GET_ITEM(self->tx_data, i)) ||
                PyByteArray_GET_SIZE(PyList_GET_ITEM(self->tx_data, i)) != 8) {
                PyErr_SetString(PyExc_TypeError, "GroupCore: odrive tx_data must be bytearrays of 8");
                return -1;
            }
        }
    } else if (self->kind == KIND_DJI) {
        if (m != 22 || !PyDict_CheckExact(ITEM(1)) || float_list(ITEM(2), n, "rpm_limit") < 0 ||
            float_list(ITEM(3), n, "count") < 0 || float_list(ITEM(4), n, "prev_raw") < 0 ||
            float_list(ITEM(5), n, "prev_rpm") < 0 || float_list(ITEM(6), n, "prev_t") < 0 ||
            float_list(ITEM(7), n, "torque_constant") < 0 || !PyList_CheckExact(ITEM(8)) ||
            float_list(ITEM(9), n, "slots") < 0) {
            goto bad;
        }
        HOLD(self->index, ITEM(1)); HOLD(self->limit, ITEM(2)); HOLD(self->count, ITEM(3));
        HOLD(self->prev_raw, ITEM(4)); HOLD(self->prev_rpm, ITEM(5)); HOLD(self->prev_t, ITEM(6));
        HOLD(self->torque_constant, ITEM(7)); HOLD(self->tx_msgs, ITEM(8));
        PyObject *data = PyList_New(n);
        if (data == NULL) return -1;
        self->tx_data = data;
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *slot = PyList_GET_ITEM(ITEM(9), i);
            if (!PyTuple_CheckExact(slot) || PyTuple_GET_SIZE(slot) != 4 ||
                !PyByteArray_CheckExact(PyTuple_GET_ITEM(slot, 0)) ||
                PyByteArray_GET_SIZE(PyTuple_GET_ITEM(slot, 0)) != 8) {
                PyErr_SetString(PyExc_TypeError, "GroupCore: dji slots must be (bytearray(8), offset, q, 1/q)");
                return -1;
            }
            Py_INCREF(PyTuple_GET_ITEM(slot, 0));
            PyList_SET_ITEM(data, i, PyTuple_GET_ITEM(slot, 0));
            self->tx_offset[i] = PyLong_AsSsize_t(PyTuple_GET_ITEM(slot, 1));
            self->raw_per_Nm[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(slot, 2));
            self->Nm_per_raw[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(slot, 3));
            if (self->tx_offset[i] < 0 || self->tx_offset[i] > 6) {
                PyErr_SetString(PyExc_ValueError, "GroupCore: dji slot offset must be 0..6");
                return -1;
            }
        }
        self->speed_aided = PyObject_IsTrue(ITEM(10));
        for (int k = 0; k < 9; k++) {
            self->c[k] = D(11 + k);
        }
        self->ic[0] = PyLong_AsLong(ITEM(20)); self->ic[1] = PyLong_AsLong(ITEM(21));
    } else {
        goto bad;
    }
#undef D
#undef ITEM
    return PyErr_Occurred() ? -1 : 0;
bad:
    if (!PyErr_Occurred()) {
        PyErr_SetString(PyExc_TypeError, "GroupCore: not a compiled_codec() tuple of a known protocol");
    }
    return -1;
}

/* ---- reading a can.Message -------------------------------------------------------------------------------- */

static int attr_true(PyObject *msg, PyObject *name)
{
    PyObject *v = PyObject_GetAttr(msg, name);
    if (v == NULL) return -1;
    int r = PyObject_IsTrue(v);
    Py_DECREF(v);
    return r;
}

/* msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd (-1 on an exception) */
static int wrong_frame_type(PyObject *msg)
{
    int r;
    if ((r = attr_true(msg, s_is_extended_id)) != 0) return r;
    if ((r = attr_true(msg, s_is_remote_frame)) != 0) return r;
    if ((r = attr_true(msg, s_is_error_frame)) != 0) return r;
    return attr_true(msg, s_is_fd);
}

/* the wheel index a dict maps the id to, -1 if absent, -2 on an exception */
static Py_ssize_t lookup(PyObject *dict, PyObject *key)
{
    PyObject *v = PyDict_GetItemWithError(dict, key); /* borrowed */
    if (v == NULL) {
        return PyErr_Occurred() ? -2 : -1;
    }
    return PyLong_AsSsize_t(v);
}

/* msg.dlc == 8 and len(msg.data) == 8: the 8 data bytes copied to out (1), or not (0), -1 on an exception */
static int data8(PyObject *msg, unsigned char out[8])
{
    PyObject *dlc = PyObject_GetAttr(msg, s_dlc);
    if (dlc == NULL) return -1;
    long d = PyLong_AsLong(dlc);
    Py_DECREF(dlc);
    if (d == -1 && PyErr_Occurred()) return -1;
    PyObject *data = PyObject_GetAttr(msg, s_data);
    if (data == NULL) return -1;
    int ok;
    if (PyByteArray_Check(data)) {
        ok = PyByteArray_GET_SIZE(data) == 8;
        if (ok) memcpy(out, PyByteArray_AS_STRING(data), 8);
    } else if (PyBytes_Check(data)) {
        ok = PyBytes_GET_SIZE(data) == 8;
        if (ok) memcpy(out, PyBytes_AS_STRING(data), 8);
    } else {
        Py_buffer b;
        if (PyObject_GetBuffer(data, &b, PyBUF_SIMPLE) < 0) {
            Py_DECREF(data);
            return -1;
        }
        ok = b.len == 8;
        if (ok) memcpy(out, b.buf, 8);
        PyBuffer_Release(&b);
    }
    Py_DECREF(data);
    return ok && d == 8;
}

static int get_timestamp(PyObject *msg, double *t)
{
    PyObject *v = PyObject_GetAttr(msg, s_timestamp);
    if (v == NULL) return -1;
    *t = PyFloat_AsDouble(v);
    Py_DECREF(v);
    return (*t == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int set_item(PyObject *list, Py_ssize_t i, double v)
{
    PyObject *f = PyFloat_FromDouble(v);
    if (f == NULL) return -1;
    return PyList_SetItem(list, i, f); /* steals f, releases the float it replaces */
}

static double item(PyObject *list, Py_ssize_t i)
{
    return PyFloat_AsDouble(PyList_GET_ITEM(list, i));
}

static double le_float(const unsigned char *p)
{
    uint32_t u = (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
    float f;
    memcpy(&f, &u, 4);
    return (double)f;
}

/* ---- decode (the protocols' decode), exceptions as -100 ---------------------------------------------------- */

#define EXC (-100)

/* drivers/odrive.py, ODriveProtocol.decode */
static int odrive_decode(GroupCore *self, PyObject *msg)
{
    int wrong = wrong_frame_type(msg);
    if (wrong) return wrong < 0 ? EXC : REJECT_FRAME_TYPE;
    PyObject *arb = PyObject_GetAttr(msg, s_arbitration_id);
    if (arb == NULL) return EXC;
    unsigned char b[8];
    Py_ssize_t i = lookup(self->index, arb);
    if (i >= 0) {
        Py_DECREF(arb);
        int ok = data8(msg, b);
        if (ok <= 0) return ok < 0 ? EXC : REJECT_DLC;
        double pos = le_float(b), vel = le_float(b + 4);
        double lim = item(self->limit, i), plim = self->c[0];
        if (!(-plim < pos && pos < plim && -lim < vel && vel < lim)) return REJECT_VALUE;
        double t;
        if (get_timestamp(msg, &t) < 0) return EXC;
        self->f[F_MOTOR_POS][i] = pos * self->c[1];
        self->f[F_MOTOR_VEL][i] = vel * self->c[1];
        self->f[F_STAMP][i] = t;
        self->fresh[i] = 1;
        self->f[F_MOTION_COUNT][i] = self->f[F_MOTION_COUNT][i] + 1.0;
        return (int)i;
    }
    if (i == -2) { Py_DECREF(arb); return EXC; }
    i = lookup(self->index2, arb);
    if (i >= 0) {
        Py_DECREF(arb);
        int ok = data8(msg, b);
        if (ok <= 0) return ok < 0 ? EXC : REJECT_DLC;
        double t;
        if (get_timestamp(msg, &t) < 0) return EXC;
        uint32_t err = (uint32_t)b[0] | (uint32_t)b[1] << 8 | (uint32_t)b[2] << 16 | (uint32_t)b[3] << 24;
        self->axis_error[i] = (int64_t)err;
        self->axis_state[i] = (int64_t)b[4];
        self->f[F_STATUS_STAMP][i] = t;
        self->f[F_STATUS_COUNT][i] = self->f[F_STATUS_COUNT][i] + 1.0;
        return (int)i;
    }
    if (i == -2) { Py_DECREF(arb); return EXC; }
    long a = PyLong_AsLong(arb);
    Py_DECREF(arb);
    if (a == -1 && PyErr_Occurred()) return EXC;
    long cmd = a & self->ic[0];
    return (cmd == self->ic[1] || cmd == self->ic[2]) ? REJECT_NODE : REJECT_UNKNOWN_ID;
}

/* drivers/dji.py, DJIProtocol.decode */
static int dji_decode(GroupCore *self, PyObject *msg)
{
    int wrong = wrong_frame_type(msg);
    if (wrong) return wrong < 0 ? EXC : REJECT_FRAME_TYPE;
    PyObject *arb = PyObject_GetAttr(msg, s_arbitration_id);
    if (arb == NULL) return EXC;
    Py_ssize_t i = lookup(self->index, arb);
    if (i < 0) {
        if (i == -2) { Py_DECREF(arb); return EXC; }
        long a = PyLong_AsLong(arb);
        Py_DECREF(arb);
        if (a == -1 && PyErr_Occurred()) return EXC;
        return (self->ic[0] <= a && a <= self->ic[1]) ? REJECT_NODE : REJECT_UNKNOWN_ID;
    }
    Py_DECREF(arb);
    unsigned char b[8];
    int ok = data8(msg, b);
    if (ok <= 0) return ok < 0 ? EXC : REJECT_DLC;
    /* _feedback_fields: whole numbers as floats */
    double raw = b[0] * 256.0 + b[1];
    double rpm = b[2] * 256.0 + b[3];
    double current = b[4] * 256.0 + b[5];
    if (rpm >= 32768.0) rpm -= 65536.0;
    if (current >= 32768.0) current -= 65536.0;
    double temperature = (double)b[6];
    double lim = item(self->limit, i), fs = self->c[0];
    const double A_per_raw = self->c[1], counts = self->c[3], turn = self->c[4], half = self->c[5];
    if (raw >= counts || !(-lim <= rpm && rpm <= lim) || !(-fs <= current && current <= fs)) return REJECT_VALUE;
    double t;
    if (get_timestamp(msg, &t) < 0) return EXC;
    double prev = item(self->prev_raw, i);
    if (prev < 0) {
        if (set_item(self->count, i, raw) < 0) return EXC;
    } else {
        double d = raw - prev; /* shortest way round: (-4096, 4096] */
        if (d > half) {
            d -= turn;
        } else if (d <= -half) {
            d += turn;
        }
        double dt = t - item(self->prev_t, i);
        if (self->speed_aided && 0.0 < dt && dt < self->c[6]) {
            /* whole turns missed during a gap: the mean reported speed says how far the rotor went */
            double expected = (rpm + item(self->prev_rpm, i)) * (counts / 120.0) * dt;
            double x = (expected - d) / turn;
            d += turn * (x - remainder(x, 1.0)); /* _round: half to even, exact */
        }
        if (set_item(self->count, i, item(self->count, i) + d) < 0) return EXC;
    }
    if (set_item(self->prev_raw, i, raw) < 0 || set_item(self->prev_rpm, i, rpm) < 0 ||
        set_item(self->prev_t, i, t) < 0) {
        return EXC;
    }
    self->f[F_MOTOR_POS][i] = item(self->count, i) * self->c[7];
    self->f[F_MOTOR_VEL][i] = rpm * self->c[8];
    self->f[F_MOTOR_TORQUE][i] = current * A_per_raw * item(self->torque_constant, i);
    self->f[F_TEMPERATURE][i] = temperature;
    self->f[F_STAMP][i] = t;
    self->fresh[i] = 1;
    self->f[F_MOTION_COUNT][i] = self->f[F_MOTION_COUNT][i] + 1.0;
    return (int)i;
}

/* MotorGroup.handle: decode, count, convert a motion frame to the wheel side; EXC on an exception */
static int handle(GroupCore *self, PyObject *msg)
{
    self->rx += 1.0;
    int i = self->kind == KIND_DJI ? dji_decode(self, msg) : odrive_decode(self, msg);
    if (i == EXC) return EXC;
    if (i < 0) {
        self->rejected += 1.0;
        PyObject *rc = self->reject_counts;
        if (set_item(rc, -i, item(rc, -i) + 1.0) < 0) return EXC;
        if (self->on_reject != Py_None) {
            PyObject *code = PyLong_FromLong(i); /* -1..-5: CPython's cached small ints */
            if (code == NULL) return EXC;
            PyObject *r = PyObject_CallFunctionObjArgs(self->on_reject, msg, code, NULL);
            Py_DECREF(code);
            if (r == NULL) return EXC;
            Py_DECREF(r);
        }
        return i;
    }
    double count = self->f[F_MOTION_COUNT][i];
    if (count != item(self->seen_count, i)) { /* a motion frame (not a status frame) */
        if (set_item(self->seen_count, i, count) < 0) return EXC;
        double s = self->speed_scale[i];
        self->f[F_ANGLE][i] = self->f[F_MOTOR_POS][i] * s;
        self->f[F_SPEED][i] = self->f[F_MOTOR_VEL][i] * s;
        self->f[F_TORQUE][i] = self->f[F_MOTOR_TORQUE][i] * self->torque_scale[i];
        PyObject *now = PyObject_CallNoArgs(self->clock);
        if (now == NULL) return EXC;
        double v = PyFloat_AsDouble(now);
        Py_DECREF(now);
        if (v == -1.0 && PyErr_Occurred()) return EXC;
        self->f[F_RX_TIME][i] = v;
    }
    return i;
}

static PyObject *GroupCore_handle(GroupCore *self, PyObject *msg)
{
    int i = handle(self, msg);
    if (i == EXC) return NULL;
    return PyLong_FromLong(i);
}

static double clock_now(GroupCore *self, int *err)
{
    PyObject *now = PyObject_CallNoArgs(self->clock);
    if (now == NULL) { *err = 1; return 0.0; }
    double v = PyFloat_AsDouble(now);
    Py_DECREF(now);
    if (v == -1.0 && PyErr_Occurred()) *err = 1;
    return v;
}

/* collect(recv, deadline, max_drain) -> bool: MotorGroup.collect */
static PyObject *GroupCore_collect(GroupCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "collect(recv, deadline, max_drain)");
        return NULL;
    }
    PyObject *recv = args[0];
    double deadline = PyFloat_AsDouble(args[1]);
    long max_drain = PyLong_AsLong(args[2]);
    if (PyErr_Occurred()) return NULL;
    Py_ssize_t n = self->n;
    unsigned char seen[MAX_WHEELS];
    for (Py_ssize_t i = 0; i < n; i++) {
        self->fresh[i] = 0;
        seen[i] = 0;
    }
    Py_ssize_t missing = n;
    long drained = 0;
    for (;;) {
        double timeout;
        if (missing) {
            int err = 0;
            timeout = deadline - clock_now(self, &err);
            if (err) return NULL;
            if (timeout < 0.0) timeout = 0.0;
        } else {
            if (drained >= max_drain) break;
            drained += 1;
            timeout = 0.0;
        }
        PyObject *to = PyFloat_FromDouble(timeout);
        if (to == NULL) return NULL;
        PyObject *msg = PyObject_CallOneArg(recv, to);
        Py_DECREF(to);
        if (msg == NULL) return NULL;
        if (msg == Py_None) {
            Py_DECREF(msg);
            if (!missing || timeout == 0.0) break;
            continue;
        }
        int i = handle(self, msg);
        Py_DECREF(msg);
        if (i == EXC) return NULL;
        if (i >= 0 && !seen[i] && self->fresh[i]) {
            seen[i] = 1;
            missing -= 1;
        }
    }
    return PyBool_FromLong(missing == 0);
}

/* ---- encode and send (the protocols' torque_messages, MotorGroup.send_torques) --------------------------- */

/* drivers/odrive.py float32_toward_zero: the float32 nearest t toward zero, t finite and |t| <= FLOAT32_MAX */
static float float32_toward_zero(double t)
{
    float f = (float)t; /* round to nearest, as array('f') item assignment */
    if (t >= 0.0 ? (double)f <= t : (double)f >= t) return f;
    return nextafterf(f, 0.0f);
}

/* drivers/dji.py _raw_toward_zero */
static double raw_toward_zero(double t, double raw_per_Nm, double Nm_per_raw, double lim)
{
    double a = t >= 0.0 ? t : -t;
    double x = a * raw_per_Nm;
    double r = x >= lim ? lim : x - fmod(x, 1.0);
    if (r * Nm_per_raw > a) {
        r -= 1.0;
    } else if (r < lim && (r + 1.0) * Nm_per_raw <= a) {
        r += 1.0;
    }
    return t >= 0.0 ? r : -r;
}

static void encode(GroupCore *self, const double *tm)
{
    Py_ssize_t n = self->n;
    if (self->kind == KIND_ODRIVE) {
        double lim = self->c[2];
        for (Py_ssize_t i = 0; i < n; i++) {
            double t = tm[i];
            if (!isfinite(t)) {
                t = 0.0;
            } else if (t > lim) {
                t = lim;
            } else if (t < -lim) {
                t = -lim;
            }
            float f = float32_toward_zero(t);
            uint32_t u;
            memcpy(&u, &f, 4);
            unsigned char *p = (unsigned char *)PyByteArray_AS_STRING(PyList_GET_ITEM(self->tx_data, i));
            p[0] = u & 0xff; p[1] = (u >> 8) & 0xff; p[2] = (u >> 16) & 0xff; p[3] = u >> 24; /* "<f4x" */
            p[4] = p[5] = p[6] = p[7] = 0;
        }
    } else {
        double lim = self->c[2];
        for (Py_ssize_t i = 0; i < n; i++) {
            double t = tm[i];
            double raw = isfinite(t) ? raw_toward_zero(t, self->raw_per_Nm[i], self->Nm_per_raw[i], lim) : 0.0;
            long v = (long)raw; /* a whole number in -32768..32767 */
            unsigned char *p = (unsigned char *)PyByteArray_AS_STRING(PyList_GET_ITEM(self->tx_data, i));
            Py_ssize_t o = self->tx_offset[i];
            p[o] = (unsigned char)((v >> 8) & 0xff); /* ">h" */
            p[o + 1] = (unsigned char)(v & 0xff);
        }
    }
}

/* send(tau_wheel, send, timeout, timestamp) -> frames sent: MotorGroup.send_torques */
static PyObject *GroupCore_send(GroupCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "send(tau_wheel, send, timeout, timestamp)");
        return NULL;
    }
    Py_ssize_t n = self->n;
    double tm[MAX_WHEELS];
    PyObject *tau = args[0];
    if ((PyList_CheckExact(tau) || PyTuple_CheckExact(tau)) && PySequence_Fast_GET_SIZE(tau) < n) {
        PyErr_Format(PyExc_IndexError, "send: %zd wheel torques needed", n);
        return NULL;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        double v;
        if (PyList_CheckExact(tau) || PyTuple_CheckExact(tau)) {
            v = PyFloat_AsDouble(PySequence_Fast_ITEMS(tau)[i]);
        } else {
            PyObject *o = PySequence_GetItem(tau, i);
            if (o == NULL) return NULL;
            v = PyFloat_AsDouble(o);
            Py_DECREF(o);
        }
        if (v == -1.0 && PyErr_Occurred()) return NULL;
        tm[i] = v * self->inv_torque_scale[i];
    }
    encode(self, tm);
    PyObject *send = args[1], *timeout = args[2], *ts = args[3];
    PyObject *msgs = self->tx_msgs;
    Py_ssize_t m = PyList_GET_SIZE(msgs);
    long sent = 0;
    for (Py_ssize_t k = 0; k < m; k++) {
        PyObject *msg = PyList_GET_ITEM(msgs, k);
        if (ts != Py_None && PyObject_SetAttr(msg, s_timestamp, ts) < 0) return NULL;
        PyObject *r = PyObject_CallFunctionObjArgs(send, msg, timeout, NULL);
        if (r != NULL) {
            Py_DECREF(r);
            sent += 1;
        } else if (PyErr_ExceptionMatches(self->can_error)) {
            PyErr_Clear();
            self->dropped += 1.0;
        } else {
            return NULL;
        }
    }
    self->tx += (double)sent;
    return PyLong_FromLong(sent);
}

static PyMethodDef GroupCore_methods[] = {
    {"handle", (PyCFunction)GroupCore_handle, METH_O, "handle(msg) -> wheel index or reject code"},
    {"collect", (PyCFunction)(void (*)(void))GroupCore_collect, METH_FASTCALL,
     "collect(recv, deadline, max_drain) -> every wheel fresh"},
    {"send", (PyCFunction)(void (*)(void))GroupCore_send, METH_FASTCALL,
     "send(tau_wheel, send, timeout, timestamp) -> frames sent"},
    {NULL, NULL, 0, NULL},
};

static PyMemberDef GroupCore_members[] = {
    {"rx", T_DOUBLE, offsetof(GroupCore, rx), 0, "frames received (handled)"},
    {"rejected", T_DOUBLE, offsetof(GroupCore, rejected), 0, "frames the decoder rejected"},
    {"tx", T_DOUBLE, offsetof(GroupCore, tx), 0, "torque frames sent"},
    {"dropped", T_DOUBLE, offsetof(GroupCore, dropped), 0, "torque frames not sent (CanError)"},
    {"on_reject", T_OBJECT, offsetof(GroupCore, on_reject), 0, "None or called with (msg, code) per reject"},
    {NULL, 0, 0, 0, NULL},
};

static PyTypeObject GroupCoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers._codec.GroupCore",
    .tp_basicsize = sizeof(GroupCore),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The motor group's cycle (collect, handle, send) for the ODrive and DJI codecs.",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)GroupCore_init,
    .tp_dealloc = (destructor)GroupCore_dealloc,
    .tp_methods = GroupCore_methods,
    .tp_members = GroupCore_members,
};

static struct PyModuleDef codec_module = {
    PyModuleDef_HEAD_INIT, "drivers._codec", "The motor group's cycle, compiled (see drivers/compiled.py).", -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__codec(void)
{
    if (intern_names() < 0 || PyType_Ready(&GroupCoreType) < 0) {
        return NULL;
    }
    PyObject *m = PyModule_Create(&codec_module);
    if (m == NULL) {
        return NULL;
    }
    Py_INCREF(&GroupCoreType);
    if (PyModule_AddObject(m, "GroupCore", (PyObject *)&GroupCoreType) < 0) {
        Py_DECREF(&GroupCoreType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
