/* Compiled kernels of the loop's hot path: the Levant differentiator's sub-steps (eq. 19), the RBF network
 * (eq. 16-18) with its adaptive law (eq. 29), and the wheel Kalman filters' update with one covariance.
 *
 * Optional: firmware_py/kernels.py imports this module when it was built (pip install compiles it; a machine
 * without a C compiler installs without it) and the pure-Python blocks run otherwise. The Python code in
 * firmware_py/blocks/ is the reference: tests/test_kernels.py holds these kernels to it (the differentiator bit
 * for bit, the network within 1e-12: exp comes from the C library here and from numpy there, which differ by an
 * ulp at most), the Kalman filters bit for bit, and the suite's filterpy tests hold them within 1e-12.
 *
 * The same arithmetic as the Python, in the same order, one IEEE operation at a time: the build passes
 * -ffp-contract=off so that no multiply-add is fused (pyproject.toml). Nothing here allocates except the
 * float objects written back into the differentiator's lists (from CPython's free list, as the Python does).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

/* ------------------------------------------------------------------------------------------------------------
 * Levant differentiator, three channels (firmware_py/blocks/differentiator.py, LevantDifferentiator._update3)
 * ---------------------------------------------------------------------------------------------------------- */

static int read3(PyObject *seq, double out[3], const char *what)
{
    if (PyList_CheckExact(seq) && PyList_GET_SIZE(seq) == 3) {
        for (int i = 0; i < 3; i++) {
            out[i] = PyFloat_AsDouble(PyList_GET_ITEM(seq, i));
        }
    } else if (PyTuple_CheckExact(seq) && PyTuple_GET_SIZE(seq) == 3) {
        for (int i = 0; i < 3; i++) {
            out[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(seq, i));
        }
    } else {
        PyErr_Format(PyExc_TypeError, "%s: a list or tuple of 3 floats expected", what);
        return -1;
    }
    return PyErr_Occurred() ? -1 : 0;
}

static int write3(PyObject *list, const double v[3])
{
    for (int i = 0; i < 3; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            return -1;
        }
        if (PyList_SetItem(list, i, f) < 0) { /* steals f, releases the float it replaces */
            return -1;
        }
    }
    return 0;
}

/* levant3(zeta1, zeta2, alpha, m, h, hl1, hl2): m explicit Euler sub-steps of length h of eq. 19 for the three
 * channels, alpha held fixed; zeta1, zeta2 (lists of 3 floats) are advanced in place. hl1 = h lambda1,
 * hl2 = h lambda2. */
static PyObject *levant3(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "levant3(zeta1, zeta2, alpha, m, h, hl1, hl2)");
        return NULL;
    }
    PyObject *z1s = args[0], *z2s = args[1];
    if (!PyList_CheckExact(z1s) || PyList_GET_SIZE(z1s) != 3 || !PyList_CheckExact(z2s) ||
        PyList_GET_SIZE(z2s) != 3) {
        PyErr_SetString(PyExc_TypeError, "levant3: zeta1 and zeta2 must be lists of 3 floats");
        return NULL;
    }
    double p[3], q[3], a[3];
    if (read3(z1s, p, "zeta1") < 0 || read3(z2s, q, "zeta2") < 0 || read3(args[2], a, "alpha") < 0) {
        return NULL;
    }
    long m = PyLong_AsLong(args[3]);
    double h = PyFloat_AsDouble(args[4]), hl1 = PyFloat_AsDouble(args[5]), hl2 = PyFloat_AsDouble(args[6]);
    if (PyErr_Occurred()) {
        return NULL;
    }
    for (long j = 0; j < m; j++) {
        for (int i = 0; i < 3; i++) {
            double e = p[i] - a[i]; /* eq. 19: e = zeta1 - alpha */
            if (e > 0.0) {
                p[i] += h * q[i] - hl1 * sqrt(e); /* zeta1' = nu = -lambda1 |e|^1/2 sign(e) + zeta2 */
                q[i] -= hl2;                      /* zeta2' = -lambda2 sign(e) */
            } else if (e < 0.0) {
                p[i] += h * q[i] + hl1 * sqrt(-e);
                q[i] += hl2;
            } else {
                p[i] += h * q[i];
            }
        }
    }
    if (write3(z1s, p) < 0 || write3(z2s, q) < 0) {
        return NULL;
    }
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------------------------------------
 * RBF network (firmware_py/blocks/rbf.py, RBFNetwork): bound once to the network's arrays
 * ---------------------------------------------------------------------------------------------------------- */

typedef struct {
    PyObject_HEAD
    Py_buffer centres, W, S, F; /* (N, dim), (n_out, N), (N,), (n_out,): C-contiguous float64 */
    Py_ssize_t N, dim, n_out;
    double neg_inv_eta2; /* -1 / eta^2 */
} RBFCore;

static int get_f64(PyObject *obj, Py_buffer *view, Py_ssize_t ndim, const char *what)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        return -1;
    }
    if (view->ndim != ndim || view->itemsize != 8 || view->format == NULL || strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous float64 array of %zd dimensions expected", what, ndim);
        PyBuffer_Release(view);
        view->obj = NULL;
        return -1;
    }
    return 0;
}

static void RBFCore_dealloc(RBFCore *self)
{
    if (self->centres.obj) PyBuffer_Release(&self->centres);
    if (self->W.obj) PyBuffer_Release(&self->W);
    if (self->S.obj) PyBuffer_Release(&self->S);
    if (self->F.obj) PyBuffer_Release(&self->F);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* RBFCore(centres, W, S, F_hat, neg_inv_eta2) */
static int RBFCore_init(RBFCore *self, PyObject *args, PyObject *kwds)
{
    (void)kwds;
    PyObject *c, *w, *s, *f;
    double k;
    if (!PyArg_ParseTuple(args, "OOOOd", &c, &w, &s, &f, &k)) {
        return -1;
    }
    if (get_f64(c, &self->centres, 2, "centres") < 0 || get_f64(w, &self->W, 2, "W") < 0 ||
        get_f64(s, &self->S, 1, "S") < 0 || get_f64(f, &self->F, 1, "F_hat") < 0) {
        return -1;
    }
    self->N = self->centres.shape[0];
    self->dim = self->centres.shape[1];
    self->n_out = self->W.shape[0];
    if (self->W.shape[1] != self->N || self->S.shape[0] != self->N || self->F.shape[0] != self->n_out ||
        self->dim < 1) {
        PyErr_SetString(PyExc_ValueError, "RBFCore: shapes of centres (N, dim), W (n_out, N), S (N,), F_hat (n_out,)");
        return -1;
    }
    self->neg_inv_eta2 = k;
    return 0;
}

/* basis(Z): S_j = exp(-||Z - mu_j||^2 / eta^2) (eq. 17), the squares summed in the Python's order */
static PyObject *RBFCore_basis(RBFCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 1) {
        PyErr_SetString(PyExc_TypeError, "basis(Z)");
        return NULL;
    }
    PyObject *Z = args[0];
    Py_ssize_t dim = self->dim, N = self->N;
    double z[16];
    if (dim > 16 || !(PyList_CheckExact(Z) || PyTuple_CheckExact(Z)) || PySequence_Fast_GET_SIZE(Z) < dim) {
        PyErr_SetString(PyExc_TypeError, "basis: Z must be a list or tuple of dim floats (dim <= 16)");
        return NULL;
    }
    PyObject **items = PySequence_Fast_ITEMS(Z);
    for (Py_ssize_t k = 0; k < dim; k++) {
        z[k] = PyFloat_AsDouble(items[k]);
    }
    if (PyErr_Occurred()) {
        return NULL;
    }
    const double *mu = (const double *)self->centres.buf;
    double *S = (double *)self->S.buf;
    double kq = self->neg_inv_eta2;
    for (Py_ssize_t j = 0; j < N; j++) {
        const double *m = mu + j * dim;
        double d = m[0] - z[0];
        double q = d * d;
        for (Py_ssize_t k = 1; k < dim; k++) {
            d = m[k] - z[k];
            q = q + d * d; /* sum_k (mu_jk - Z_k)^2 */
        }
        S[j] = exp(q * kq);
    }
    Py_RETURN_NONE;
}

/* output(): F_hat = W S (eq. 18) */
static PyObject *RBFCore_output(RBFCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)args;
    if (nargs != 0) {
        PyErr_SetString(PyExc_TypeError, "output()");
        return NULL;
    }
    const double *W = (const double *)self->W.buf, *S = (const double *)self->S.buf;
    double *F = (double *)self->F.buf;
    Py_ssize_t N = self->N;
    for (Py_ssize_t i = 0; i < self->n_out; i++) {
        const double *w = W + i * N;
        double acc = 0.0;
        for (Py_ssize_t j = 0; j < N; j++) {
            acc += w[j] * S[j];
        }
        F[i] = acc;
    }
    Py_RETURN_NONE;
}

/* adapt(gain, s_0 .. s_{n_out-1}, keep_0 .. keep_{n_out-1}): one Euler step of eq. 29 per channel,
 * W_ij <- keep_i W_ij + (s_i S_j) gain, with gain = dt Gamma and keep_i = 1 - dt Gamma sigma for the sigma-modified
 * law (1 and s_i = 0 freeze a channel: the dead zone of CONTROL.md section 7). */
static PyObject *RBFCore_adapt(RBFCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_ssize_t n = self->n_out, N = self->N;
    if (nargs != 1 + 2 * n || n > 16) {
        PyErr_SetString(PyExc_TypeError, "adapt(gain, s_0.., keep_0..): 1 + 2 n_out floats");
        return NULL;
    }
    double gain = PyFloat_AsDouble(args[0]), s[16], keep[16];
    for (Py_ssize_t i = 0; i < n; i++) {
        s[i] = PyFloat_AsDouble(args[1 + i]);
        keep[i] = PyFloat_AsDouble(args[1 + n + i]);
    }
    if (PyErr_Occurred()) {
        return NULL;
    }
    double *W = (double *)self->W.buf;
    const double *S = (const double *)self->S.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        double *w = W + i * N;
        for (Py_ssize_t j = 0; j < N; j++) {
            double dW = s[i] * S[j]; /* s_i S_j */
            dW = dW * gain;          /* dt Gamma s_i S_j */
            w[j] = w[j] * keep[i] + dW;
        }
    }
    Py_RETURN_NONE;
}

static PyMethodDef RBFCore_methods[] = {
    {"basis", (PyCFunction)(void (*)(void))RBFCore_basis, METH_FASTCALL, "S(Z) into S (eq. 17)."},
    {"output", (PyCFunction)(void (*)(void))RBFCore_output, METH_FASTCALL, "F_hat = W S into F_hat (eq. 18)."},
    {"adapt", (PyCFunction)(void (*)(void))RBFCore_adapt, METH_FASTCALL,
     "W_i <- keep_i W_i + gain s_i S (eq. 29, one Euler step)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject RBFCoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "firmware_py._kernels.RBFCore",
    .tp_basicsize = sizeof(RBFCore),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The RBF network's arithmetic on its own arrays: RBFCore(centres, W, S, F_hat, neg_inv_eta2).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)RBFCore_init,
    .tp_dealloc = (destructor)RBFCore_dealloc,
    .tp_methods = RBFCore_methods,
};


/* ------------------------------------------------------------------------------------------------------------
 * Wheel Kalman filters, one covariance for three wheels (firmware_py/estimator.py,
 * WheelStateEstimator._update_shared): the same expressions in the same order, on the estimator's own attributes
 * ---------------------------------------------------------------------------------------------------------- */

static PyObject *s_F01, *s_q00, *s_q01, *s_q11, *s_r_angle, *s_r_speed, *s_angle_period, *s_c00, *s_c01, *s_c10,
    *s_c11, *s_ss, *s_hi, *s_hn, *s_hmode, *s_hs, *s_steady, *s_shared_n, *s_x0, *s_x1, *s_prior0, *s_prior1,
    *s_angle_l, *s_omega_l, *s_angle_meas_l, *s_b0, *s_b1;

static int intern_names(void)
{
#define I(var, text) if ((var = PyUnicode_InternFromString(text)) == NULL) return -1
    I(s_F01, "_F01"); I(s_q00, "_q00"); I(s_q01, "_q01"); I(s_q11, "_q11"); I(s_r_angle, "r_angle");
    I(s_r_speed, "r_speed"); I(s_angle_period, "angle_period"); I(s_c00, "_c00"); I(s_c01, "_c01");
    I(s_c10, "_c10"); I(s_c11, "_c11"); I(s_ss, "_ss"); I(s_hi, "_hi"); I(s_hn, "_hn"); I(s_hmode, "_hmode");
    I(s_hs, "_hs"); I(s_steady, "steady_updates"); I(s_shared_n, "shared_updates"); I(s_x0, "_x0");
    I(s_x1, "_x1"); I(s_prior0, "_prior0"); I(s_prior1, "_prior1"); I(s_angle_l, "angle_l");
    I(s_omega_l, "omega_l"); I(s_angle_meas_l, "angle_meas_l"); I(s_b0, "_b0"); I(s_b1, "_b1");
#undef I
    return 0;
}

/* a float attribute of obj (-1 and an exception on failure) */
static int get_d(PyObject *obj, PyObject *name, double *out)
{
    PyObject *v = PyObject_GetAttr(obj, name);
    if (v == NULL) {
        return -1;
    }
    *out = PyFloat_AsDouble(v);
    Py_DECREF(v);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int get_l(PyObject *obj, PyObject *name, long *out)
{
    PyObject *v = PyObject_GetAttr(obj, name);
    if (v == NULL) {
        return -1;
    }
    *out = PyLong_AsLong(v);
    Py_DECREF(v);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

static int set_d(PyObject *obj, PyObject *name, double v)
{
    PyObject *f = PyFloat_FromDouble(v);
    if (f == NULL) {
        return -1;
    }
    int rc = PyObject_SetAttr(obj, name, f);
    Py_DECREF(f);
    return rc;
}

static int set_l(PyObject *obj, PyObject *name, long v)
{
    PyObject *i = PyLong_FromLong(v); /* 0..2: CPython's cached small ints */
    if (i == NULL) {
        return -1;
    }
    int rc = PyObject_SetAttr(obj, name, i);
    Py_DECREF(i);
    return rc;
}

/* a list attribute of obj with n elements (a borrowed-like reference: the caller decrefs) */
static PyObject *get_list(PyObject *obj, PyObject *name, Py_ssize_t n)
{
    PyObject *v = PyObject_GetAttr(obj, name);
    if (v == NULL) {
        return NULL;
    }
    if (!PyList_CheckExact(v) || PyList_GET_SIZE(v) != n) {
        PyErr_Format(PyExc_TypeError, "kf3_shared: attribute %U must be a list of %zd", name, n);
        Py_DECREF(v);
        return NULL;
    }
    return v;
}

static int set_item(PyObject *list, Py_ssize_t i, double v)
{
    PyObject *f = PyFloat_FromDouble(v);
    if (f == NULL) {
        return -1;
    }
    return PyList_SetItem(list, i, f); /* steals f, releases the float it replaces */
}

static double item_d(PyObject *list, Py_ssize_t i)
{
    return PyFloat_AsDouble(PyList_GET_ITEM(list, i));
}

/* element i of a list, a tuple (no object made) or any other sequence (numpy arrays: a numpy scalar each) */
static double seq_item(PyObject *seq, Py_ssize_t i)
{
    if (PyList_CheckExact(seq) || PyTuple_CheckExact(seq)) {
        return PyFloat_AsDouble(PySequence_Fast_ITEMS(seq)[i]);
    }
    PyObject *v = PySequence_GetItem(seq, i);
    if (v == NULL) {
        return -1.0;
    }
    double d = PyFloat_AsDouble(v);
    Py_DECREF(v);
    return d;
}

/* Python's x % 1.0 for floats (Objects/floatobject.c, float_rem), then x - that: estimator._floor */
static double py_floor(double x)
{
    double mod = fmod(x, 1.0);
    if (mod != 0.0) {
        if (mod < 0.0) {
            mod += 1.0;
        }
    } else {
        mod = copysign(0.0, 1.0);
    }
    return x - mod;
}

/* kf3_shared(est, predict, fresh, wheel_angle, wheel_speed, u0, u1, u2): WheelStateEstimator._update_shared */
static PyObject *kf3_shared(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "kf3_shared(est, predict, fresh, wheel_angle, wheel_speed, u0, u1, u2)");
        return NULL;
    }
    PyObject *est = args[0], *wa = args[3], *ws = args[4];
    int predict = PyObject_IsTrue(args[1]), fresh = PyObject_IsTrue(args[2]);
    double u0 = PyFloat_AsDouble(args[5]), u1 = PyFloat_AsDouble(args[6]), u2 = PyFloat_AsDouble(args[7]);
    if (predict < 0 || fresh < 0 || PyErr_Occurred()) {
        return NULL;
    }
    int mode = !fresh ? 0 : (ws == Py_None ? 1 : 2);
    if (mode != 0 && (!PySequence_Check(wa) || PySequence_Size(wa) != 3)) {
        PyErr_SetString(PyExc_TypeError, "kf3_shared: wheel_angle must be a sequence of 3 floats");
        return NULL;
    }
    if (mode == 2 && (!PySequence_Check(ws) || PySequence_Size(ws) != 3)) {
        PyErr_SetString(PyExc_TypeError, "kf3_shared: wheel_speed must be a sequence of 3 floats");
        return NULL;
    }
    double dt, q00, q01, q11, r0, r1, period, p00, p01, p10, p11, hn, count;
    long ss, hi, hmode;
    if (get_d(est, s_F01, &dt) || get_d(est, s_q00, &q00) || get_d(est, s_q01, &q01) || get_d(est, s_q11, &q11) ||
        get_d(est, s_r_angle, &r0) || get_d(est, s_r_speed, &r1) || get_d(est, s_angle_period, &period) ||
        get_l(est, s_ss, &ss) || get_l(est, s_hi, &hi) || get_d(est, s_hn, &hn) || get_l(est, s_hmode, &hmode)) {
        return NULL;
    }
    PyObject *hs = get_list(est, s_hs, 2);
    if (hs == NULL) {
        return NULL;
    }
    PyObject *lists[11] = {NULL};
    PyObject *names[11] = {s_x0, s_x1, s_prior0, s_prior1, s_angle_l, s_omega_l, s_angle_meas_l, s_b0, s_b1,
                           NULL, NULL};
    PyObject *result = NULL;
    double k00 = 0.0, k01 = 0.0, k10 = 0.0, k11 = 0.0;
    for (int j = 0; j < 9; j++) {
        if ((lists[j] = get_list(est, names[j], 3)) == NULL) {
            goto done;
        }
    }
    if (predict && mode != 0 && ss == mode) {
        /* the cycle: this update's gain and posterior are those of two updates ago */
        hi ^= 1;
        PyObject *h = PyList_GET_ITEM(hs, hi);
        if (!PyList_CheckExact(h) || PyList_GET_SIZE(h) != 8) {
            PyErr_SetString(PyExc_TypeError, "kf3_shared: _hs must hold two lists of 8 floats");
            goto done;
        }
        p00 = item_d(h, 0); p01 = item_d(h, 1); p10 = item_d(h, 2); p11 = item_d(h, 3);
        k00 = item_d(h, 4); k01 = item_d(h, 5); k10 = item_d(h, 6); k11 = item_d(h, 7);
        if (set_l(est, s_hi, hi) || set_d(est, s_c00, p00) || set_d(est, s_c01, p01) || set_d(est, s_c10, p10) ||
            set_d(est, s_c11, p11) || get_d(est, s_steady, &count) || set_d(est, s_steady, count + 1.0)) {
            goto done;
        }
    } else {
        if (get_d(est, s_shared_n, &count) || set_d(est, s_shared_n, count + 1.0) || get_d(est, s_c00, &p00) ||
            get_d(est, s_c01, &p01) || get_d(est, s_c10, &p10) || get_d(est, s_c11, &p11)) {
            goto done;
        }
        if (predict) { /* P = F P F^T + Q (the arithmetic of _predict) */
            double f00 = p00 + dt * p10;
            double f01 = p01 + dt * p11;
            double n00 = (f00 + f01 * dt) + q00, n01 = f01 + q01, n10 = (p10 + p11 * dt) + q01, n11 = p11 + q11;
            p00 = n00; p01 = n01; p10 = n10; p11 = n11;
        }
        if (mode == 2) { /* the arithmetic of _update2: K = P S^-1, Joseph form */
            double s00 = p00 + r0;
            double s11 = p11 + r1;
            double det = s00 * s11 - p01 * p10;
            double si00 = s11 / det, si01 = -p01 / det, si10 = -p10 / det, si11 = s00 / det;
            k00 = p00 * si00 + p01 * si10;
            k01 = p00 * si01 + p01 * si11;
            k10 = p10 * si00 + p11 * si10;
            k11 = p10 * si01 + p11 * si11;
            double a00 = 1.0 - k00, a01 = -k01, a10 = -k10, a11 = 1.0 - k11;
            double m00 = a00 * p00 + a01 * p10;
            double m01 = a00 * p01 + a01 * p11;
            double m10 = a10 * p00 + a11 * p10;
            double m11 = a10 * p01 + a11 * p11;
            double kr00 = k00 * r0, kr01 = k01 * r1, kr10 = k10 * r0, kr11 = k11 * r1;
            double n00 = (m00 * a00 + m01 * a01) + (kr00 * k00 + kr01 * k01);
            double n01 = (m00 * a10 + m01 * a11) + (kr00 * k10 + kr01 * k11);
            double n10 = (m10 * a00 + m11 * a01) + (kr10 * k00 + kr11 * k01);
            double n11 = (m10 * a10 + m11 * a11) + (kr10 * k10 + kr11 * k11);
            p00 = n00; p01 = n01; p10 = n10; p11 = n11;
        } else if (mode == 1) { /* the arithmetic of _update1 */
            double si = 1.0 / (p00 + r0);
            k00 = p00 * si;
            k10 = p10 * si;
            double a00 = 1.0 - k00, a10 = -k10;
            double m00 = a00 * p00, m01 = a00 * p01;
            double m10 = a10 * p00 + p10, m11 = a10 * p01 + p11;
            double kr0 = k00 * r0, kr1 = k10 * r0;
            double n00 = m00 * a00 + kr0 * k00, n01 = (m00 * a10 + m01) + kr0 * k10;
            double n10 = m10 * a00 + kr1 * k00, n11 = (m10 * a10 + m11) + kr1 * k10;
            p00 = n00; p01 = n01; p10 = n10; p11 = n11;
        }
        /* P_k == P_(k-2): a cycle of period 2 (or a fixed point) from here on */
        int proper = predict && mode != 0;
        PyObject *h = PyList_GET_ITEM(hs, hi ^ 1);
        if (!PyList_CheckExact(h) || PyList_GET_SIZE(h) != 8) {
            PyErr_SetString(PyExc_TypeError, "kf3_shared: _hs must hold two lists of 8 floats");
            goto done;
        }
        if (proper && mode == hmode && hn >= 1.0 && p00 == item_d(h, 0) && p01 == item_d(h, 1) &&
            p10 == item_d(h, 2) && p11 == item_d(h, 3)) {
            ss = mode;
        } else {
            ss = 0;
        }
        double hv[8] = {p00, p01, p10, p11, k00, k01, k10, k11};
        for (int j = 0; j < 8; j++) {
            if (set_item(h, j, hv[j]) < 0) {
                goto done;
            }
        }
        hi ^= 1;
        if (proper && mode == hmode) {
            hn += 1.0;
        } else {
            hn = proper ? 1.0 : 0.0;
            hmode = proper ? mode : 0;
        }
        if (set_l(est, s_ss, ss) || set_l(est, s_hi, hi) || set_d(est, s_hn, hn) || set_l(est, s_hmode, hmode) ||
            set_d(est, s_c00, p00) || set_d(est, s_c01, p01) || set_d(est, s_c10, p10) || set_d(est, s_c11, p11)) {
            goto done;
        }
    }
    /* the states, each wheel with its own torques and innovation */
    {
        PyObject *X0 = lists[0], *X1 = lists[1], *PR0 = lists[2], *PR1 = lists[3], *A = lists[4], *Wl = lists[5],
                 *M = lists[6], *B0 = lists[7], *B1 = lists[8];
        for (Py_ssize_t i = 0; i < 3; i++) {
            double x0 = item_d(X0, i), x1 = item_d(X1, i), phi;
            if (predict) { /* x = F x + B u */
                PyObject *b0 = PyList_GET_ITEM(B0, i), *b1 = PyList_GET_ITEM(B1, i);
                if (!PyList_CheckExact(b0) || PyList_GET_SIZE(b0) != 3 || !PyList_CheckExact(b1) ||
                    PyList_GET_SIZE(b1) != 3) {
                    PyErr_SetString(PyExc_TypeError, "kf3_shared: _b0, _b1 must be 3 lists of 3 floats");
                    goto done;
                }
                x0 = (x0 + dt * x1) + (item_d(b0, 0) * u0 + item_d(b0, 1) * u1 + item_d(b0, 2) * u2);
                x1 = x1 + (item_d(b1, 0) * u0 + item_d(b1, 1) * u1 + item_d(b1, 2) * u2);
                if (set_item(PR0, i, x0) < 0 || set_item(PR1, i, x1) < 0) {
                    goto done;
                }
            }
            if (mode == 0) {
                phi = x0;
            } else {
                phi = seq_item(wa, i);
                if (period > 0.0) {
                    phi += period * py_floor((x0 - phi) / period + 0.5);
                }
                double y0 = phi - x0;
                if (mode == 2) {
                    double y1 = seq_item(ws, i) - x1;
                    double n0 = x0 + (k00 * y0 + k01 * y1), n1 = x1 + (k10 * y0 + k11 * y1);
                    x0 = n0;
                    x1 = n1;
                } else {
                    x0 = x0 + k00 * y0;
                    x1 = x1 + k10 * y0;
                }
            }
            if (PyErr_Occurred() || set_item(X0, i, x0) < 0 || set_item(A, i, x0) < 0 || set_item(X1, i, x1) < 0 ||
                set_item(Wl, i, x1) < 0 || set_item(M, i, phi) < 0) {
                goto done;
            }
        }
    }
    result = Py_None;
    Py_INCREF(result);
done:
    Py_DECREF(hs);
    for (int j = 0; j < 9; j++) {
        Py_XDECREF(lists[j]);
    }
    return result;
}

/* ------------------------------------------------------------------------------------------------------------ */

static PyMethodDef module_methods[] = {
    {"levant3", (PyCFunction)(void (*)(void))levant3, METH_FASTCALL,
     "levant3(zeta1, zeta2, alpha, m, h, hl1, hl2): m Euler sub-steps of eq. 19 for 3 channels, in place."},
    {"kf3_shared", (PyCFunction)(void (*)(void))kf3_shared, METH_FASTCALL,
     "kf3_shared(est, predict, fresh, wheel_angle, wheel_speed, u0, u1, u2): WheelStateEstimator._update_shared."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef kernels_module = {
    PyModuleDef_HEAD_INIT, "firmware_py._kernels",
    "Compiled kernels of the controller's hot path (optional; see firmware_py/kernels.py).", -1, module_methods,
};

PyMODINIT_FUNC PyInit__kernels(void)
{
    if (intern_names() < 0 || PyType_Ready(&RBFCoreType) < 0) {
        return NULL;
    }
    PyObject *m = PyModule_Create(&kernels_module);
    if (m == NULL) {
        return NULL;
    }
    Py_INCREF(&RBFCoreType);
    if (PyModule_AddObject(m, "RBFCore", (PyObject *)&RBFCoreType) < 0) {
        Py_DECREF(&RBFCoreType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
