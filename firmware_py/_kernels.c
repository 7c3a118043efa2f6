/* Compiled kernels of the loop's hot path: the Levant differentiator's sub-steps (eq. 19), the RBF network
 * (eq. 16-18) with its adaptive law (eq. 29), the wheel Kalman filters' update with one covariance, and the realtime
 * cycle's fusion rule (firmware_py/fusion.py).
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

static void rbf_basis_raw(RBFCore *self, const double *z)
{
    Py_ssize_t dim = self->dim, N = self->N;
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
        S[j] = exp(q * kq); /* eq. 17 */
    }
}

static void rbf_output_raw(RBFCore *self)
{
    const double *W = (const double *)self->W.buf, *S = (const double *)self->S.buf;
    double *F = (double *)self->F.buf;
    Py_ssize_t N = self->N;
    for (Py_ssize_t i = 0; i < self->n_out; i++) {
        const double *w = W + i * N;
        double acc = 0.0;
        for (Py_ssize_t j = 0; j < N; j++) {
            acc += w[j] * S[j]; /* eq. 18 */
        }
        F[i] = acc;
    }
}

static void rbf_adapt_raw(RBFCore *self, double gain, const double *s, const double *keep)
{
    double *W = (double *)self->W.buf;
    const double *S = (const double *)self->S.buf;
    Py_ssize_t N = self->N;
    for (Py_ssize_t i = 0; i < self->n_out; i++) {
        double *w = W + i * N;
        for (Py_ssize_t j = 0; j < N; j++) {
            double dW = s[i] * S[j]; /* s_i S_j */
            dW = dW * gain;          /* dt Gamma s_i S_j */
            w[j] = w[j] * keep[i] + dW; /* eq. 29 */
        }
    }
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
    (void)N;
    rbf_basis_raw(self, z);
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
    rbf_output_raw(self);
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
    (void)N;
    rbf_adapt_raw(self, gain, s, keep);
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

/* WheelStateEstimator._update_shared(predict, fresh, wheel_angle, wheel_speed, u0, u1, u2) on est: 0, or -1 with
 * an exception */
static int kf3_shared_impl(PyObject *est, int predict, int fresh, PyObject *wa, PyObject *ws, double u0, double u1,
                           double u2)
{
    int mode = !fresh ? 0 : (ws == Py_None ? 1 : 2);
    if (mode != 0 && (!PySequence_Check(wa) || PySequence_Size(wa) != 3)) {
        PyErr_SetString(PyExc_TypeError, "kf3_shared: wheel_angle must be a sequence of 3 floats");
        return -1;
    }
    if (mode == 2 && (!PySequence_Check(ws) || PySequence_Size(ws) != 3)) {
        PyErr_SetString(PyExc_TypeError, "kf3_shared: wheel_speed must be a sequence of 3 floats");
        return -1;
    }
    double dt, q00, q01, q11, r0, r1, period, p00, p01, p10, p11, hn, count;
    long ss, hi, hmode;
    if (get_d(est, s_F01, &dt) || get_d(est, s_q00, &q00) || get_d(est, s_q01, &q01) || get_d(est, s_q11, &q11) ||
        get_d(est, s_r_angle, &r0) || get_d(est, s_r_speed, &r1) || get_d(est, s_angle_period, &period) ||
        get_l(est, s_ss, &ss) || get_l(est, s_hi, &hi) || get_d(est, s_hn, &hn) || get_l(est, s_hmode, &hmode)) {
        return -1;
    }
    PyObject *hs = get_list(est, s_hs, 2);
    if (hs == NULL) {
        return -1;
    }
    PyObject *lists[11] = {NULL};
    PyObject *names[11] = {s_x0, s_x1, s_prior0, s_prior1, s_angle_l, s_omega_l, s_angle_meas_l, s_b0, s_b1,
                           NULL, NULL};
    int result = -1;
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
    result = 0;
done:
    Py_DECREF(hs);
    for (int j = 0; j < 9; j++) {
        Py_XDECREF(lists[j]);
    }
    return result;
}

/* kf3_shared(est, predict, fresh, wheel_angle, wheel_speed, u0, u1, u2): WheelStateEstimator._update_shared */
static PyObject *kf3_shared(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "kf3_shared(est, predict, fresh, wheel_angle, wheel_speed, u0, u1, u2)");
        return NULL;
    }
    int predict = PyObject_IsTrue(args[1]), fresh = PyObject_IsTrue(args[2]);
    double u0 = PyFloat_AsDouble(args[5]), u1 = PyFloat_AsDouble(args[6]), u2 = PyFloat_AsDouble(args[7]);
    if (predict < 0 || fresh < 0 || PyErr_Occurred()) {
        return NULL;
    }
    if (kf3_shared_impl(args[0], predict, fresh, args[3], args[4], u0, u1, u2) < 0) {
        return NULL;
    }
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------------------------------------------------------
 * The estimator's whole update in the common case (firmware_py/estimator.py, StateEstimator.update): the wheel
 * filters' shared update (above) and the odometry (OmniOdometry.update), the same expressions in the same order
 * ---------------------------------------------------------------------------------------------------------- */

static PyObject *s_started, *s_use_speed, *s_wheels, *s_odometry, *s_t_prev, *s_kf3, *s_shared, *s_dt,
    *s_dt_rtol, *s_updates, *s_r, *s_L, *s_x1_l, *s_x2_l, *s_phi_prev, *s_set_dt;
static double CA1, SA1, CA2, SA2; /* cos, sin of the wheels' body angles alpha_1, alpha_2 (set_wheel_angles) */
static int have_angles = 0;

static int intern_names2(void)
{
#define I(var, text) if ((var = PyUnicode_InternFromString(text)) == NULL) return -1
    I(s_started, "_started"); I(s_use_speed, "use_speed"); I(s_wheels, "wheels"); I(s_odometry, "odometry");
    I(s_t_prev, "_t_prev"); I(s_kf3, "_kf3"); I(s_shared, "_shared"); I(s_dt, "_dt"); I(s_dt_rtol, "dt_rtol");
    I(s_updates, "updates"); I(s_set_dt, "_set_dt"); I(s_r, "r"); I(s_L, "L"); I(s_x1_l, "x1_l"); I(s_x2_l, "x2_l");
    I(s_phi_prev, "_phi_prev");
#undef I
    return 0;
}

/* set_wheel_angles(ca1, sa1, ca2, sa2): firmware_py/model.py's _CA1, _SA1, _CA2, _SA2, the same floats */
static PyObject *set_wheel_angles(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "set_wheel_angles(ca1, sa1, ca2, sa2)");
        return NULL;
    }
    double v[4];
    for (int i = 0; i < 4; i++) {
        v[i] = PyFloat_AsDouble(args[i]);
    }
    if (PyErr_Occurred()) {
        return NULL;
    }
    CA1 = v[0]; SA1 = v[1]; CA2 = v[2]; SA2 = v[3];
    have_angles = 1;
    Py_RETURN_NONE;
}

static int attr_true(PyObject *obj, PyObject *name)
{
    PyObject *v = PyObject_GetAttr(obj, name);
    if (v == NULL) {
        return -1;
    }
    int t = PyObject_IsTrue(v);
    Py_DECREF(v);
    return t;
}

/* OmniOdometry.update(wheel_angle, wheel_speed) with wheel_angle, wheel_speed lists of 3 floats */
static int odo_impl(PyObject *odo, PyObject *wa, PyObject *ws, double *x1a, double *x2a)
{
    double r, L;
    if (get_d(odo, s_r, &r) || get_d(odo, s_L, &L)) {
        return -1;
    }
    PyObject *x1 = get_list(odo, s_x1_l, 3);
    if (x1 == NULL) return -1;
    PyObject *prev = get_list(odo, s_phi_prev, 3);
    if (prev == NULL) { Py_DECREF(x1); return -1; }
    PyObject *x2 = get_list(odo, s_x2_l, 3);
    if (x2 == NULL) { Py_DECREF(x1); Py_DECREF(prev); return -1; }
    int rc = -1;
    double a0 = seq_item(wa, 0), a1 = seq_item(wa, 1), a2 = seq_item(wa, 2);
    double d0 = a0 - item_d(prev, 0), d1 = a1 - item_d(prev, 1), d2 = a2 - item_d(prev, 2);
    double X0 = item_d(x1, 0), X1 = item_d(x1, 1), X2 = item_d(x1, 2);
    double w0 = seq_item(ws, 0), w1 = seq_item(ws, 1), w2 = seq_item(ws, 2);
    if (PyErr_Occurred()) goto out;
    {
        double pv[3] = {a0, a1, a2};
        if (write3(prev, pv) < 0) goto out;
        double dtheta = r / (3.0 * L) * (d0 + d1 + d2); /* delta theta = r/(3L) sum delta phi_i */
        double th = X2 + 0.5 * dtheta;                   /* theta_mid */
        double st = sin(th), ct = cos(th);
        double s1 = st * CA1 + ct * SA1, c1 = ct * CA1 - st * SA1;
        double s2 = st * CA2 + ct * SA2, c2 = ct * CA2 - st * SA2;
        double k = 2.0 * r / 3.0;
        double q[3] = {X0 + k * (-st * d0 - s1 * d1 - s2 * d2), X1 + k * (ct * d0 + c1 * d1 + c2 * d2), X2 + dtheta};
        if (write3(x1, q) < 0) goto out;
        x1a[0] = q[0]; x1a[1] = q[1]; x1a[2] = q[2];
        /* the velocity at the new theta: q' = r P(theta)^-1 omega_w */
        st = sin(q[2]);
        ct = cos(q[2]);
        s1 = st * CA1 + ct * SA1; c1 = ct * CA1 - st * SA1;
        s2 = st * CA2 + ct * SA2; c2 = ct * CA2 - st * SA2;
        double v[3] = {k * (-st * w0 - s1 * w1 - s2 * w2), k * (ct * w0 + c1 * w1 + c2 * w2),
                       r / (3.0 * L) * (w0 + w1 + w2)};
        if (write3(x2, v) < 0) goto out;
        x2a[0] = v[0]; x2a[1] = v[1]; x2a[2] = v[2];
    }
    rc = 0;
out:
    Py_DECREF(x1);
    Py_DECREF(prev);
    Py_DECREF(x2);
    return rc;
}

typedef struct {
    PyObject_HEAD
    Py_buffer x1, x2; /* the odometry's x1, x2 arrays (3 floats each), bound once */
} Est3;

static void Est3_dealloc(Est3 *self)
{
    if (self->x1.obj) PyBuffer_Release(&self->x1);
    if (self->x2.obj) PyBuffer_Release(&self->x2);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Est3(x1, x2): the odometry's arrays */
static int Est3_init(Est3 *self, PyObject *args, PyObject *kwds)
{
    (void)kwds;
    PyObject *a, *b;
    if (!PyArg_ParseTuple(args, "OO", &a, &b)) return -1;
    if (get_f64(a, &self->x1, 1, "x1") < 0 || get_f64(b, &self->x2, 1, "x2") < 0) return -1;
    if (self->x1.shape[0] != 3 || self->x2.shape[0] != 3) {
        PyErr_SetString(PyExc_ValueError, "Est3: x1 and x2 must have 3 elements");
        return -1;
    }
    return 0;
}

/* update(est, t, wheel_angle, wheel_speed, tau, fresh) -> True: StateEstimator.update done (a new dt rebuilds
 * F, B, Q by calling WheelStateEstimator._set_dt); False: the case is not the common one (not started, the wheels'
 * covariances apart, some wheels fresh and some not): nothing was changed, the Python must run */
static PyObject *est3(Est3 *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "est3(est, t, wheel_angle, wheel_speed, tau, fresh)");
        return NULL;
    }
    if (!have_angles) {
        Py_RETURN_FALSE;
    }
    PyObject *est = args[0], *wa = args[2], *ws = args[3], *tau = args[4], *fresh = args[5];
    double t = PyFloat_AsDouble(args[1]);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    int started = attr_true(est, s_started);
    if (started <= 0) {
        if (started < 0) return NULL;
        Py_RETURN_FALSE;
    }
    int use_speed = attr_true(est, s_use_speed);
    if (use_speed < 0) return NULL;
    if (!use_speed) ws = Py_None;
    PyObject *w = PyObject_GetAttr(est, s_wheels);
    if (w == NULL) return NULL;
    PyObject *odo = NULL, *meas = NULL, *omega = NULL, *result = NULL;
    PyObject *k = PyObject_GetAttr(w, s_kf3);
    if (k == NULL) { PyErr_Clear(); result = Py_False; goto done; } /* not a WheelStateEstimator */
    int has_kernel = k != Py_None;
    Py_DECREF(k);
    int shared = attr_true(w, s_shared);
    if (shared < 0) goto done;
    int all_fresh = 1, none_fresh = 0;
    if (fresh != Py_None) {
        int f[3];
        for (int i = 0; i < 3; i++) {
            PyObject *v = PySequence_GetItem(fresh, i);
            if (v == NULL) goto done;
            f[i] = PyObject_IsTrue(v);
            Py_DECREF(v);
            if (f[i] < 0) goto done;
        }
        all_fresh = f[0] && f[1] && f[2];
        none_fresh = !(f[0] || f[1] || f[2]);
    }
    if (!has_kernel || !shared || !(all_fresh || none_fresh)) { result = Py_False; goto done; }
    double t_prev, dt_now, rtol, updates;
    if (get_d(est, s_t_prev, &t_prev) || get_d(w, s_dt, &dt_now) || get_d(w, s_dt_rtol, &rtol)) goto done;
    double dt = t - t_prev;
    int predict = dt > 0.0;
    int rebuild = predict && fabs(dt - dt_now) > rtol * dt_now; /* F, B, Q for the new dt (after the count) */
    if (!(PyList_CheckExact(tau) || PyTuple_CheckExact(tau)) || PySequence_Fast_GET_SIZE(tau) != 3) {
        result = Py_False; /* (the Python reads any sequence) */
        goto done;
    }
    double u0 = seq_item(tau, 0), u1 = seq_item(tau, 1), u2 = seq_item(tau, 2);
    if (PyErr_Occurred()) goto done;
    /* WheelStateEstimator.update: count, then the shared update */
    if (get_d(w, s_updates, &updates) || set_d(w, s_updates, updates + 1.0)) goto done;
    if (rebuild) { /* WheelStateEstimator._set_dt itself: a rare step, its arithmetic stays the Python's */
        PyObject *dtf = PyFloat_FromDouble(dt);
        if (dtf == NULL) goto done;
        PyObject *r = PyObject_CallMethodOneArg(w, s_set_dt, dtf);
        Py_DECREF(dtf);
        if (r == NULL) goto done;
        Py_DECREF(r);
    }
    if (kf3_shared_impl(w, predict, all_fresh, wa, ws, u0, u1, u2) < 0) goto done;
    if (set_d(est, s_t_prev, t) < 0) goto done;
    /* the odometry from the measured angles and the filtered speeds */
    if ((odo = PyObject_GetAttr(est, s_odometry)) == NULL) goto done;
    if ((meas = get_list(w, s_angle_meas_l, 3)) == NULL || (omega = get_list(w, s_omega_l, 3)) == NULL) goto done;
    if (odo_impl(odo, meas, omega, (double *)self->x1.buf, (double *)self->x2.buf) < 0) goto done;
    result = Py_True;
done:
    Py_XINCREF(result);
    Py_DECREF(w);
    Py_XDECREF(odo);
    Py_XDECREF(meas);
    Py_XDECREF(omega);
    return result;
}

static PyMethodDef Est3_methods[] = {
    {"update", (PyCFunction)(void (*)(void))est3, METH_FASTCALL,
     "update(est, t, wheel_angle, wheel_speed, tau, fresh) -> True (StateEstimator.update done) or False."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject Est3Type = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "firmware_py._kernels.Est3",
    .tp_basicsize = sizeof(Est3),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "StateEstimator.update in the common case: Est3(odometry.x1, odometry.x2).update(est, t, ...).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Est3_init,
    .tp_dealloc = (destructor)Est3_dealloc,
    .tp_methods = Est3_methods,
};

/* ------------------------------------------------------------------------------------------------------------
 * The realtime cycle's fusion rule (firmware_py/fusion.py, carry_forward), bound to the wheels' feedback arrays
 * ---------------------------------------------------------------------------------------------------------- */

typedef struct {
    PyObject_HEAD
    Py_buffer angle, speed, stamp, fresh; /* WheelFeedback's arrays: float64 x 3, bool */
    Py_ssize_t n;
} Carry;

static void Carry_dealloc(Carry *self)
{
    if (self->angle.obj) PyBuffer_Release(&self->angle);
    if (self->speed.obj) PyBuffer_Release(&self->speed);
    if (self->stamp.obj) PyBuffer_Release(&self->stamp);
    if (self->fresh.obj) PyBuffer_Release(&self->fresh);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Carry(angle, speed, stamp, fresh) */
static int Carry_init(Carry *self, PyObject *args, PyObject *kwds)
{
    (void)kwds;
    PyObject *a, *w, *st, *f;
    if (!PyArg_ParseTuple(args, "OOOO", &a, &w, &st, &f)) return -1;
    if (get_f64(a, &self->angle, 1, "angle") < 0 || get_f64(w, &self->speed, 1, "speed") < 0 ||
        get_f64(st, &self->stamp, 1, "stamp") < 0) {
        return -1;
    }
    if (PyObject_GetBuffer(f, &self->fresh, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        self->fresh.obj = NULL;
        return -1;
    }
    self->n = self->angle.shape[0];
    if (self->fresh.ndim != 1 || self->fresh.itemsize != 1 || self->fresh.format == NULL ||
        strcmp(self->fresh.format, "?") != 0 || self->fresh.shape[0] != self->n || self->speed.shape[0] != self->n ||
        self->stamp.shape[0] != self->n) {
        PyErr_SetString(PyExc_TypeError, "Carry: angle, speed, stamp (float64) and fresh (bool) of one length");
        return -1;
    }
    return 0;
}

/* carry(t_now, max_age, angle_now, speed_now, fuse, carry): carry_forward on the bound arrays; angle_now,
 * speed_now, fuse lists of n, carry None or a list of n speeds */
static PyObject *Carry_carry(Carry *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "carry(t_now, max_age, angle_now, speed_now, fuse, carry)");
        return NULL;
    }
    double t_now = PyFloat_AsDouble(args[0]), max_age = PyFloat_AsDouble(args[1]);
    if (PyErr_Occurred()) return NULL;
    PyObject *angle_now = args[2], *speed_now = args[3], *fuse = args[4], *carry = args[5];
    Py_ssize_t n = self->n;
    if (!PyList_CheckExact(angle_now) || !PyList_CheckExact(speed_now) || !PyList_CheckExact(fuse) ||
        PyList_GET_SIZE(angle_now) != n || PyList_GET_SIZE(speed_now) != n || PyList_GET_SIZE(fuse) != n ||
        (carry != Py_None && (!PyList_CheckExact(carry) || PyList_GET_SIZE(carry) != n))) {
        PyErr_Format(PyExc_TypeError, "carry: angle_now, speed_now, fuse (and carry, or None) lists of %zd", n);
        return NULL;
    }
    const double *angle = (const double *)self->angle.buf, *speed = (const double *)self->speed.buf,
                 *stamp = (const double *)self->stamp.buf;
    const unsigned char *fresh = (const unsigned char *)self->fresh.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        double a = angle[i];
        double w = speed[i];
        if (set_item(speed_now, i, w) < 0) return NULL;
        if (carry != Py_None) {
            w = PyFloat_AsDouble(PyList_GET_ITEM(carry, i));
            if (w == -1.0 && PyErr_Occurred()) return NULL;
        }
        double age = t_now - stamp[i];
        int ok = 0.0 <= age && age < max_age;
        if (set_item(angle_now, i, ok ? a + w * age : a) < 0) return NULL;
        PyObject *b = (ok && fresh[i]) ? Py_True : Py_False;
        Py_INCREF(b);
        PyList_SetItem(fuse, i, b);
    }
    Py_RETURN_NONE;
}

static PyMethodDef Carry_methods[] = {
    {"carry", (PyCFunction)(void (*)(void))Carry_carry, METH_FASTCALL,
     "carry(t_now, max_age, angle_now, speed_now, fuse, carry): fusion.carry_forward on the bound arrays."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CarryType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "firmware_py._kernels.Carry",
    .tp_basicsize = sizeof(Carry),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "firmware_py.fusion.carry_forward bound to the feedback arrays: Carry(angle, speed, stamp, fresh).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Carry_init,
    .tp_dealloc = (destructor)Carry_dealloc,
    .tp_methods = Carry_methods,
};

/* ------------------------------------------------------------------------------------------------------------
 * The DSC step (firmware_py/controllers/dsc.py, DSCController.step): eq. 11, 19, 16-18, 26 / 47, 7-8, 29, 23, in
 * the paper's derivation order, the same expressions in the same order as the Python (which stays the reference)
 * ---------------------------------------------------------------------------------------------------------- */

/* the parameter tuple's layout (firmware_py/controllers/dsc.py, DSCController._core_params) */
enum {
    P_BARRIER, P_SATURATING, P_DEAD_ZONE, P_HAS_RHO_MAX, P_RHO_MAX,
    P_K1, P_K2 = P_K1 + 3, P_K3 = P_K2 + 3, P_KB1SQ = P_K3 + 3, P_KB2SQ = P_KB1SQ + 3, P_DELTA = P_KB2SQ + 3,
    P_LO = P_DELTA + 3, P_HI = P_LO + 3,
    P_HALF_S = P_HI + 3, P_EPS, P_GAMMA, P_SIGMA, P_GAMMA_RHO, P_SIGMA_RHO, P_K_LAMBDA,
    P_GI_XY, P_GI_W, P_B1, P_B2, P_CA1, P_SA1, P_CA2, P_SA2, P_TS, P_LAMBDA1, P_LAMBDA2, P_SUBSTEPS,
    P_COUNT
};

/* offsets in the controller's signals (firmware_py/controllers/base.py, SIGNALS) */
enum { O_X1D = 0, O_X1D_DOT = 3, O_Z1 = 6, O_Z2 = 9, O_ALPHA = 12, O_ZETA2 = 15, O_S = 18, O_F_HAT = 21, O_LAM = 24,
       O_V = 27, O_TAU = 30, O_RHO = 33, O_COUNT = 34 };

typedef struct {
    PyObject_HEAD
    RBFCore *net;
    Py_buffer sig;
    PyObject *zeta1, *zeta2, *lam; /* the differentiator's and the auxiliary system's lists, advanced in place */
    double p[P_COUNT];
} DSCCore;

static void DSCCore_dealloc(DSCCore *self)
{
    if (self->sig.obj) PyBuffer_Release(&self->sig);
    Py_XDECREF(self->net);
    Py_XDECREF(self->zeta1);
    Py_XDECREF(self->zeta2);
    Py_XDECREF(self->lam);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int list3(PyObject *o, const char *what)
{
    if (!PyList_CheckExact(o) || PyList_GET_SIZE(o) != 3) {
        PyErr_Format(PyExc_TypeError, "DSCCore: %s must be a list of 3 floats", what);
        return -1;
    }
    return 0;
}

/* DSCCore(net_core, signals, params, zeta1, zeta2, lam) */
static int DSCCore_init(DSCCore *self, PyObject *args, PyObject *kwds)
{
    (void)kwds;
    PyObject *net, *sig, *params, *z1, *z2, *lam;
    if (!PyArg_ParseTuple(args, "O!OO!OOO", &RBFCoreType, &net, &sig, &PyTuple_Type, &params, &z1, &z2, &lam)) {
        return -1;
    }
    if (PyTuple_GET_SIZE(params) != P_COUNT) {
        PyErr_Format(PyExc_ValueError, "DSCCore: %d parameters expected, got %zd", P_COUNT, PyTuple_GET_SIZE(params));
        return -1;
    }
    for (int i = 0; i < P_COUNT; i++) {
        self->p[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(params, i));
    }
    if (PyErr_Occurred() || list3(z1, "zeta1") || list3(z2, "zeta2") || list3(lam, "lam")) {
        return -1;
    }
    if (((RBFCore *)net)->n_out != 3 || ((RBFCore *)net)->dim != 3) {
        PyErr_SetString(PyExc_ValueError, "DSCCore: the network must have 3 inputs and 3 outputs");
        return -1;
    }
    if (get_f64(sig, &self->sig, 1, "signals") < 0) {
        return -1;
    }
    if (self->sig.shape[0] != O_COUNT) {
        PyErr_Format(PyExc_ValueError, "DSCCore: signals must have %d elements", O_COUNT);
        return -1;
    }
    Py_INCREF(net); self->net = (RBFCore *)net;
    Py_INCREF(z1); self->zeta1 = z1;
    Py_INCREF(z2); self->zeta2 = z2;
    Py_INCREF(lam); self->lam = lam;
    return 0;
}

/* the signals of a step that ends here (the Python's _log): x1d, x1d_dot, zeta2, lam, rho; z1, z2, alpha, F_hat,
 * s and v are already in place */
static int dsc_log(DSCCore *self, double *sig, const double *xd, const double *vd, double rho)
{
    for (int i = 0; i < 3; i++) {
        sig[O_X1D + i] = xd[i];
        sig[O_X1D_DOT + i] = vd[i];
        sig[O_ZETA2 + i] = item_d(self->zeta2, i);
        sig[O_LAM + i] = item_d(self->lam, i);
    }
    sig[O_RHO] = rho;
    return PyErr_Occurred() ? -1 : 0;
}

/* sat(v) for wheel i (eq. 7; Saturation.clip: NaN -> 0) */
static double clip(const double *p, int i, double v)
{
    double lo = p[P_LO + i], hi = p[P_HI + i];
    if (v > hi) return hi;
    if (v < lo) return lo;
    if (v != v) return 0.0;
    return v;
}

/* step(x1, x2, xd, vd, dt, rho, first) -> 0 (tau, signals written; the new rho in signals[rho_hat]),
 * 1 + i (a barrier reached on axis i: |z1| >= kb1 or |z2| >= kb2, or NaN), 4 (theta not finite),
 * 5 (v not finite); on 1..5 the signals are those the Python logs and nothing else changed but zeta's reset */
static PyObject *DSCCore_step(DSCCore *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "step(x1, x2, xd, vd, dt, rho, first)");
        return NULL;
    }
    const double *p = self->p;
    double *sig = (double *)self->sig.buf;
    double q[3], qd[3], xd[3], vd[3];
    for (int i = 0; i < 3; i++) {
        q[i] = seq_item(args[0], i);
        qd[i] = seq_item(args[1], i);
        xd[i] = seq_item(args[2], i);
        vd[i] = seq_item(args[3], i);
    }
    int has_dt = args[4] != Py_None;
    double dt = has_dt ? PyFloat_AsDouble(args[4]) : 0.0;
    double rho = PyFloat_AsDouble(args[5]);
    int first = PyObject_IsTrue(args[6]);
    if (PyErr_Occurred() || first < 0) {
        return NULL;
    }
    int barrier = p[P_BARRIER] != 0.0, saturating = p[P_SATURATING] != 0.0;
    double s[3], psi[3];
    for (int i = 0; i < 3; i++) {
        /* Step 1 */
        double e1 = q[i] - xd[i];              /* z1 = x1 - x1d */
        double a = vd[i] - p[P_K1 + i] * e1;   /* eq. 11: alpha = x1d' - K1 z1 */
        /* Step 2 */
        double e2 = qd[i] - a;                 /* z2 = x2 - alpha */
        sig[O_Z1 + i] = e1;
        sig[O_ALPHA + i] = a;
        sig[O_Z2 + i] = e2;
        if (barrier) {
            double d1 = p[P_KB1SQ + i] - e1 * e1;
            double d2 = p[P_KB2SQ + i] - e2 * e2;
            if (!(d1 > 0.0 && d2 > 0.0)) { /* |z| >= kb (or NaN): constraint breach */
                if (dsc_log(self, sig, xd, vd, rho) < 0) return NULL;
                return PyLong_FromLong(1 + i);
            }
            s[i] = e2 / d2;          /* s_i = z2 / (kb2^2 - z2^2) */
            psi[i] = d2 * e1 / d1;   /* Psi_i = (kb2^2 - z2^2) z1 / (kb1^2 - z1^2) */
        } else {
            s[i] = e2;   /* eq. 47: s -> z2 */
            psi[i] = e1; /* eq. 47: Psi -> z1 */
        }
    }
    if (first) { /* zeta1(0) = alpha(0), zeta2(0) = 0 */
        double al[3] = {sig[O_ALPHA], sig[O_ALPHA + 1], sig[O_ALPHA + 2]}, zero[3] = {0.0, 0.0, 0.0};
        if (write3(self->zeta1, al) < 0 || write3(self->zeta2, zero) < 0) return NULL;
    }
    double zeta2[3], lam[3];
    for (int i = 0; i < 3; i++) {
        zeta2[i] = item_d(self->zeta2, i); /* zeta2 ~ alpha' (eq. 19) */
        lam[i] = item_d(self->lam, i);
    }
    /* RBF network (eq. 16-18), Z = x2 */
    RBFCore *net = self->net;
    rbf_basis_raw(net, qd);
    rbf_output_raw(net);
    const double *Fh = (const double *)net->F.buf;
    /* Control law */
    double eps = p[P_EPS], hs = p[P_HALF_S], u[3], st = 0.0;
    for (int i = 0; i < 3; i++) {
        double si = s[i];
        double th = tanh(si / eps);
        st += si * th;
        /* eq. 26: u = zeta2 - k2 z2 - 1/2 s - Psi - W^T S - rho tanh(s/eps) + k3 lam   (eq. 47: hs = k3 = 0, s = z2) */
        u[i] = zeta2[i] - p[P_K2 + i] * sig[O_Z2 + i] - hs * si - psi[i] - Fh[i] - rho * th + p[P_K3 + i] * lam[i];
        sig[O_F_HAT + i] = Fh[i];
    }
    double theta = q[2];
    if (!(theta - theta == 0.0)) { /* theta NaN/Inf: G^-1(theta) is undefined */
        if (dsc_log(self, sig, xd, vd, rho) < 0) return NULL;
        return PyLong_FromLong(4);
    }
    /* v = G^-1(theta) u (firmware_py/model.py, ReducedModel.g_inv_apply) */
    double sn = sin(theta), cs = cos(theta);
    double gx = p[P_GI_XY], c = p[P_GI_W] * u[2];
    double s1 = sn * p[P_CA1] + cs * p[P_SA1], c1 = cs * p[P_CA1] - sn * p[P_SA1];
    double s2 = sn * p[P_CA2] + cs * p[P_SA2], c2 = cs * p[P_CA2] - sn * p[P_SA2];
    double v[3] = {gx * (-sn * u[0] + cs * u[1]) + c, gx * (-s1 * u[0] + c1 * u[1]) + c,
                   gx * (-s2 * u[0] + c2 * u[1]) + c};
    if (!(v[0] - v[0] == 0.0 && v[1] - v[1] == 0.0 && v[2] - v[2] == 0.0)) { /* NaN or +-Inf */
        if (dsc_log(self, sig, xd, vd, rho) < 0) return NULL;
        return PyLong_FromLong(5);
    }
    double tau[3];
    for (int i = 0; i < 3; i++) {
        tau[i] = saturating ? clip(p, i, v[i]) : v[i]; /* eq. 7-8: tau = sat(v) */
        sig[O_TAU + i] = tau[i];
        sig[O_V + i] = v[i];
        sig[O_S + i] = s[i];
    }
    /* Adaptive laws (eq. 29), explicit Euler */
    double Ts = has_dt ? dt : p[P_TS];
    double G = p[P_GAMMA], keep = 1.0 - Ts * G * p[P_SIGMA];
    if (p[P_DEAD_ZONE] != 0.0) {
        /* a dead zone on s (CONTROL.md section 7, not in the paper): W_i frozen in the band, rho driven by
         * s - delta sat(s/delta) */
        double sw[3], lk[3];
        st = 0.0;
        for (int i = 0; i < 3; i++) {
            double si = s[i], di = p[P_DELTA + i], sd;
            if (si > di) {
                sd = si - di;
            } else if (si < -di) {
                sd = si + di;
            } else {
                sw[i] = 0.0;
                lk[i] = 1.0;
                continue;
            }
            st += sd * tanh(sd / eps);
            sw[i] = si;
            lk[i] = keep;
        }
        rbf_adapt_raw(net, Ts * G, sw, lk);
    } else {
        double lk[3] = {keep, keep, keep};
        rbf_adapt_raw(net, Ts * G, s, lk); /* dW_i/dt = Gamma (S s_i - sigma W_i) */
    }
    rho = rho + Ts * p[P_GAMMA_RHO] * (st - p[P_SIGMA_RHO] * rho); /* d rho/dt = gamma_rho (sum s tanh(s/eps) - sigma_rho rho) */
    if (p[P_HAS_RHO_MAX] != 0.0) { /* projection of rho onto [0, rho_max] (CONTROL.md section 7; not in the paper) */
        double rmax = p[P_RHO_MAX];
        rho = rho < 0.0 ? 0.0 : (rho > rmax ? rmax : rho);
    }
    /* Auxiliary system (eq. 23), Delta tau = tau - v: lam' = -K_lambda lam + G(theta) Delta tau */
    if (saturating) {
        double d0 = tau[0] - v[0], d1 = tau[1] - v[1], d2 = tau[2] - v[2], b1 = p[P_B1], K = p[P_K_LAMBDA];
        double g[3] = {-b1 * (sn * d0 + s1 * d1 + s2 * d2), b1 * (cs * d0 + c1 * d1 + c2 * d2),
                       p[P_B2] * (d0 + d1 + d2)}; /* G(theta) Delta tau (eq. 6) */
        for (int i = 0; i < 3; i++) {
            lam[i] += Ts * (-K * lam[i] + g[i]);
        }
        if (write3(self->lam, lam) < 0) return NULL;
    }
    /* Dynamic surface: advance the differentiator with this period's alpha (eq. 19); a longer period keeps the
     * sub-step length (up to 4x the sub-steps, then longer sub-steps): DSCController._diff_substeps */
    long m = (long)p[P_SUBSTEPS];
    if (has_dt) {
        double r = Ts / p[P_TS];
        if (r > 1.5) m *= (r <= 2.5 ? 2 : (r <= 3.5 ? 3 : 4));
    }
    double h = Ts / (double)m, hl1 = h * p[P_LAMBDA1], hl2 = h * p[P_LAMBDA2];
    double z1v[3], a[3] = {sig[O_ALPHA], sig[O_ALPHA + 1], sig[O_ALPHA + 2]};
    for (int i = 0; i < 3; i++) {
        z1v[i] = item_d(self->zeta1, i);
    }
    for (long j = 0; j < m; j++) {
        for (int i = 0; i < 3; i++) {
            double e = z1v[i] - a[i]; /* eq. 19 */
            if (e > 0.0) {
                z1v[i] += h * zeta2[i] - hl1 * sqrt(e);
                zeta2[i] -= hl2;
            } else if (e < 0.0) {
                z1v[i] += h * zeta2[i] + hl1 * sqrt(-e);
                zeta2[i] += hl2;
            } else {
                z1v[i] += h * zeta2[i];
            }
        }
    }
    if (write3(self->zeta1, z1v) < 0 || write3(self->zeta2, zeta2) < 0) return NULL;
    if (dsc_log(self, sig, xd, vd, rho) < 0) return NULL;
    return PyLong_FromLong(0);
}

static PyMethodDef DSCCore_methods[] = {
    {"step", (PyCFunction)(void (*)(void))DSCCore_step, METH_FASTCALL,
     "step(x1, x2, xd, vd, dt, rho, first) -> 0, or the breach: 1 + axis (barrier), 4 (theta), 5 (v)."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject DSCCoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "firmware_py._kernels.DSCCore",
    .tp_basicsize = sizeof(DSCCore),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "DSCController.step's arithmetic: DSCCore(net_core, signals, params, zeta1, zeta2, lam).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)DSCCore_init,
    .tp_dealloc = (destructor)DSCCore_dealloc,
    .tp_methods = DSCCore_methods,
};

/* ------------------------------------------------------------------------------------------------------------ */

static PyMethodDef module_methods[] = {
    {"levant3", (PyCFunction)(void (*)(void))levant3, METH_FASTCALL,
     "levant3(zeta1, zeta2, alpha, m, h, hl1, hl2): m Euler sub-steps of eq. 19 for 3 channels, in place."},
    {"set_wheel_angles", (PyCFunction)(void (*)(void))set_wheel_angles, METH_FASTCALL,
     "set_wheel_angles(ca1, sa1, ca2, sa2): the wheels' body angles for est3's odometry."},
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
    if (intern_names() < 0 || intern_names2() < 0 || PyType_Ready(&RBFCoreType) < 0 || PyType_Ready(&DSCCoreType) < 0 ||
        PyType_Ready(&Est3Type) < 0 || PyType_Ready(&CarryType) < 0) {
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
    Py_INCREF(&Est3Type);
    if (PyModule_AddObject(m, "Est3", (PyObject *)&Est3Type) < 0) {
        Py_DECREF(&Est3Type);
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&DSCCoreType);
    if (PyModule_AddObject(m, "DSCCore", (PyObject *)&DSCCoreType) < 0) {
        Py_DECREF(&DSCCoreType);
        Py_DECREF(m);
        return NULL;
    }
    Py_INCREF(&CarryType);
    if (PyModule_AddObject(m, "Carry", (PyObject *)&CarryType) < 0) {
        Py_DECREF(&CarryType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
