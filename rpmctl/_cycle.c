/* The controller's per-cycle numerics, compiled: CycleKinematics.forward_jacobian and
 * .closure (kinematics.py), Estimator.update and TaskPD.compute (control.py).
 *
 * The same arithmetic as the Python code, operation for operation and in the same order, so
 * that a cycle here gives the same doubles as there (built with -ffp-contract=off: no fused
 * multiply-add; -fno-builtin-sin/-cos: no sincos() merging; sqrt is exact, cos and sin are
 * the libm calls Python's math module makes, and hypot *is* Python's math.hypot, called).
 * The same errors as well: a division by zero raises ZeroDivisionError, cos/sin of an
 * infinity and round() of a NaN or an infinity raise what Python raises.
 * tests/test_cycle_compiled.py compares the two bit for bit.  The Python code is the
 * documented form; this file is only its faster form, and the Python runs when it is not
 * built (no C compiler at install).
 *
 * For Python floats (what the loop passes: the HAL's readings and replay's are floats): a numpy
 * scalar comes back as a float here and as a numpy scalar from the Python code, an int beyond
 * 2**53 is rounded to a double here before it is subtracted, and numpy's division by zero
 * gives inf there where this raises.
 *
 * Kin(ax, ay, la, lb2, bias, estimate_type)        the five 3-tuples of CycleKinematics
 *   .forward_jacobian(q0, q1, q2) -> (x, y, S, margin)
 *   .closure(q0, q1, q2, x, y) -> (r1, r2, r3)
 *   .update(q, prev, w, dt, period, alpha, tau) -> Estimate   (Estimator.update's numerics;
 *       the caller keeps prev = q and w = the result's qd)
 * pd(est, rx, ry, rvx, rvy, gains, output_type) -> ControlOutput
 *   gains = (kpx, kpy, kvx, kvy, limit0, limit1, limit2)
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>

#if defined(FLT_EVAL_METHOD) && FLT_EVAL_METHOD != 0
#error "doubles evaluated at a wider precision (x87): not Python's arithmetic; the Python form runs instead"
#endif

/* what control.py expects of this module */
#define PROTOCOL 1

static PyObject *hypot_fn; /* math.hypot */

typedef struct {
    PyObject_HEAD
    double ax[3], ay[3], la[3], lb2[3], bias[3];
    double last[9]; /* the reading of the last forward_jacobian() and its elbow points */
    PyObject *estimate_type;
} Kin;

/* ---------------------------------------------------------------- Python's float semantics */
static int zero_division(void)
{
    PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
    return -1;
}

#define DIV(out, a, b)                 \
    do {                               \
        double den_ = (b);             \
        if (den_ == 0.0) {             \
            zero_division();           \
            return NULL;               \
        }                              \
        (out) = (a) / den_;            \
    } while (0)

/* math.cos / math.sin: a NaN out of a non-NaN argument (an infinity) is a domain error */
static int trig(double t, double *c, double *s)
{
    double cv = cos(t);
    if (isnan(cv) && !isnan(t)) {
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    double sv = sin(t);
    if (isnan(sv) && !isnan(t)) {
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    *c = cv;
    *s = sv;
    return 0;
}

/* math.sqrt: a NaN out of a non-NaN argument (a negative one) is a domain error */
static int py_sqrt(double v, double *out)
{
    double r = sqrt(v);
    if (isnan(r) && !isnan(v)) {
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    *out = r;
    return 0;
}

static int py_hypot(double a, double b, double *out)
{
    PyObject *args[2];
    args[0] = PyFloat_FromDouble(a);
    args[1] = PyFloat_FromDouble(b);
    if (args[0] == NULL || args[1] == NULL) {
        Py_XDECREF(args[0]);
        Py_XDECREF(args[1]);
        return -1;
    }
    PyObject *r = PyObject_Vectorcall(hypot_fn, args, 2, NULL);
    Py_DECREF(args[0]);
    Py_DECREF(args[1]);
    if (r == NULL)
        return -1;
    *out = PyFloat_AsDouble(r);
    Py_DECREF(r);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* round(v) of a float, as a float: half to even; NaN and infinities raise as Python's do */
static int py_round(double v, double *out)
{
    if (isnan(v)) {
        PyErr_SetString(PyExc_ValueError, "cannot convert float NaN to integer");
        return -1;
    }
    if (isinf(v)) {
        PyErr_SetString(PyExc_OverflowError, "cannot convert float infinity to integer");
        return -1;
    }
    double r = round(v);
    if (fabs(v - r) == 0.5)
        r = 2.0 * round(v / 2.0);
    *out = r;
    return 0;
}

static int as_double(PyObject *o, double *out)
{
    double v = PyFloat_AsDouble(o);
    if (v == -1.0 && PyErr_Occurred())
        return -1;
    *out = v;
    return 0;
}

static int three(PyObject *o, double *out, const char *what)
{
    PyObject *seq = PySequence_Fast(o, what);
    if (seq == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != 3) {
        PyErr_Format(PyExc_ValueError, "%s: three values expected", what);
        Py_DECREF(seq);
        return -1;
    }
    for (int i = 0; i < 3; i++) {
        if (as_double(PySequence_Fast_GET_ITEM(seq, i), &out[i]) < 0) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return 0;
}

static PyObject *tuple_of(Py_ssize_t n, const double *v)
{
    PyObject *t = PyTuple_New(n);
    if (t == NULL)
        return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, f);
    }
    return t;
}

/* an instance of a tuple subclass (a NamedTuple) from its items: tuple.__new__(type, items),
 * as the NamedTuple's own __new__ makes it (whatever a tuple holds besides its items in this
 * Python version, a cached hash say, is set up by tuple's own constructor); steals the
 * references in items (all of them, also on failure) */
static PyObject *named(PyObject *type, Py_ssize_t n, PyObject **items)
{
    PyObject *t = NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (items[i] == NULL)
            goto fail;
    }
    t = PyTuple_New(n);
    if (t == NULL)
        goto fail;
    for (Py_ssize_t i = 0; i < n; i++)
        PyTuple_SET_ITEM(t, i, items[i]);
    PyObject *args = PyTuple_Pack(1, t);
    Py_DECREF(t);
    if (args == NULL)
        return NULL;
    PyObject *r = PyTuple_Type.tp_new((PyTypeObject *)type, args, NULL);
    Py_DECREF(args);
    return r;
fail:
    for (Py_ssize_t i = 0; i < n; i++)
        Py_XDECREF(items[i]);
    return NULL;
}

static int fastargs(const char *name, Py_ssize_t nargs, Py_ssize_t want)
{
    if (nargs != want) {
        PyErr_Format(PyExc_TypeError, "%s() takes %zd arguments (%zd given)", name, want, nargs);
        return -1;
    }
    return 0;
}

/* ---------------------------------------------------------------- Kin */
static PyObject *Kin_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    PyObject *ax, *ay, *la, *lb2, *bias, *est;
    static char *kwlist[] = {"ax", "ay", "la", "lb2", "bias", "estimate_type", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OOOOOO", kwlist, &ax, &ay, &la, &lb2, &bias, &est))
        return NULL;
    if (!PyType_Check(est) || !PyType_IsSubtype((PyTypeObject *)est, &PyTuple_Type)) {
        PyErr_SetString(PyExc_TypeError, "estimate_type must be a tuple subclass (a NamedTuple)");
        return NULL;
    }
    Kin *self = (Kin *)type->tp_alloc(type, 0);
    if (self == NULL)
        return NULL;
    if (three(ax, self->ax, "ax") < 0 || three(ay, self->ay, "ay") < 0 || three(la, self->la, "la") < 0
        || three(lb2, self->lb2, "lb2") < 0 || three(bias, self->bias, "bias") < 0) {
        Py_DECREF(self);
        return NULL;
    }
    for (int i = 0; i < 9; i++)
        self->last[i] = Py_NAN;
    Py_INCREF(est);
    self->estimate_type = est;
    return (PyObject *)self;
}

static void Kin_dealloc(Kin *self)
{
    Py_XDECREF(self->estimate_type);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* CycleKinematics.forward_jacobian: x, y, S (row-major), margin; stores last[] */
static int fj(Kin *k, double q0, double q1, double q2, double *x_out, double *y_out, double *S,
              double *margin)
{
    const double *ax = k->ax, *ay = k->ay, *la = k->la, *lb2 = k->lb2, *bias = k->bias;
    double t0 = q0 + bias[0];
    double t1 = q1 + bias[1];
    double t2 = q2 + bias[2];
    double c0, s0, c1, s1, c2, s2;
    if (trig(t0, &c0, &s0) < 0 || trig(t1, &c1, &s1) < 0 || trig(t2, &c2, &s2) < 0)
        return -1;
    double bx0 = ax[0] + la[0] * c0;
    double by0 = ay[0] + la[0] * s0;
    double bx1 = ax[1] + la[1] * c1;
    double by1 = ay[1] + la[1] * s1;
    double bx2 = ax[2] + la[2] * c2;
    double by2 = ay[2] + la[2] * s2;
    double d0 = bx0 * bx0 + by0 * by0 - lb2[0];
    double d1 = bx1 * bx1 + by1 * by1 - lb2[1];
    double d2 = bx2 * bx2 + by2 * by2 - lb2[2];
    double a11 = 2.0 * (bx1 - bx0);
    double a12 = 2.0 * (by1 - by0);
    double a21 = 2.0 * (bx2 - bx0);
    double a22 = 2.0 * (by2 - by0);
    double r1 = d1 - d0;
    double r2 = d2 - d0;
    double det = a11 * a22 - a12 * a21;
    if (det == 0.0)
        return zero_division();
    double x = (r1 * a22 - a12 * r2) / det;
    double y = (a11 * r2 - a21 * r1) / det;
    double ux0 = x - bx0, uy0 = y - by0;
    double ux1 = x - bx1, uy1 = y - by1;
    double ux2 = x - bx2, uy2 = y - by2;
    double n0, n1, n2;
    if (py_hypot(ux0, uy0, &n0) < 0 || py_hypot(ux1, uy1, &n1) < 0 || py_hypot(ux2, uy2, &n2) < 0)
        return -1;
    if (n0 == 0.0)
        return zero_division();
    double sn0 = (c0 * uy0 - s0 * ux0) / n0;
    if (n1 == 0.0)
        return zero_division();
    double sn1 = (c1 * uy1 - s1 * ux1) / n1;
    if (n2 == 0.0)
        return zero_division();
    double sn2 = (c2 * uy2 - s2 * ux2) / n2;
    double e0 = la[0] * sn0 * n0, e1 = la[1] * sn1 * n1, e2 = la[2] * sn2 * n2;
    if (e0 == 0.0)
        return zero_division();
    double k0 = 1.0 / e0;
    if (e1 == 0.0)
        return zero_division();
    double k1 = 1.0 / e1;
    if (e2 == 0.0)
        return zero_division();
    double k2 = 1.0 / e2;
    S[0] = ux0 * k0;
    S[1] = uy0 * k0;
    S[2] = ux1 * k1;
    S[3] = uy1 * k1;
    S[4] = ux2 * k2;
    S[5] = uy2 * k2;
    /* min(abs(sn0), abs(sn1), abs(sn2)): Python's min keeps the first unless a later one is less */
    double m = fabs(sn0);
    if (fabs(sn1) < m)
        m = fabs(sn1);
    if (fabs(sn2) < m)
        m = fabs(sn2);
    *margin = m;
    *x_out = x;
    *y_out = y;
    double *l = k->last;
    l[0] = q0, l[1] = q1, l[2] = q2, l[3] = bx0, l[4] = by0, l[5] = bx1, l[6] = by1, l[7] = bx2, l[8] = by2;
    return 0;
}

static PyObject *fj_result(double x, double y, const double *S, double margin)
{
    PyObject *St = tuple_of(6, S);
    if (St == NULL)
        return NULL;
    PyObject *r = PyTuple_New(4);
    if (r == NULL) {
        Py_DECREF(St);
        return NULL;
    }
    PyObject *fx = PyFloat_FromDouble(x), *fy = PyFloat_FromDouble(y), *fm = PyFloat_FromDouble(margin);
    PyTuple_SET_ITEM(r, 2, St);
    if (fx == NULL || fy == NULL || fm == NULL) {
        Py_XDECREF(fx);
        Py_XDECREF(fy);
        Py_XDECREF(fm);
        Py_DECREF(r);
        return NULL;
    }
    PyTuple_SET_ITEM(r, 0, fx);
    PyTuple_SET_ITEM(r, 1, fy);
    PyTuple_SET_ITEM(r, 3, fm);
    return r;
}

static PyObject *Kin_forward_jacobian(Kin *self, PyObject *const *args, Py_ssize_t nargs)
{
    double q0, q1, q2, x, y, S[6], margin;
    if (fastargs("forward_jacobian", nargs, 3) < 0 || as_double(args[0], &q0) < 0 || as_double(args[1], &q1) < 0
        || as_double(args[2], &q2) < 0)
        return NULL;
    if (fj(self, q0, q1, q2, &x, &y, S, &margin) < 0)
        return NULL;
    return fj_result(x, y, S, margin);
}

/* kinematics._miss: how far circle i misses the intersection of circles j and k nearest (x, y) */
static int miss(double jx, double jy, double j2, double kx, double ky, double k2, double ix, double iy,
                double i2, double x, double y, double *out)
{
    double dx = kx - jx, dy = ky - jy;
    double d2 = dx * dx + dy * dy;
    double d;
    if (py_sqrt(d2, &d) < 0)
        return -1;
    double den = 2.0 * d;
    if (den == 0.0)
        return zero_division();
    double a = (j2 - k2 + d2) / den;
    double h2 = j2 - a * a;
    if (h2 < 0.0) {
        *out = Py_HUGE_VAL;
        return 0;
    }
    if (d == 0.0)
        return zero_division();
    double ex = dx / d, ey = dy / d;
    double mx = jx + a * ex, my = jy + a * ey;
    double h;
    if (py_sqrt(h2, &h) < 0)
        return -1;
    if ((x - mx) * -ey + (y - my) * ex < 0.0)
        h = -h;
    double px = mx - h * ey - ix, py = my + h * ex - iy;
    double r, ri;
    if (py_sqrt(px * px + py * py, &r) < 0 || py_sqrt(i2, &ri) < 0)
        return -1;
    *out = fabs(r - ri);
    return 0;
}

static PyObject *Kin_closure(Kin *self, PyObject *const *args, Py_ssize_t nargs)
{
    double q0, q1, q2, x, y;
    if (fastargs("closure", nargs, 5) < 0 || as_double(args[0], &q0) < 0 || as_double(args[1], &q1) < 0
        || as_double(args[2], &q2) < 0 || as_double(args[3], &x) < 0 || as_double(args[4], &y) < 0)
        return NULL;
    const double *lb2 = self->lb2, *l = self->last;
    double bx0 = l[3], by0 = l[4], bx1 = l[5], by1 = l[6], bx2 = l[7], by2 = l[8];
    if (!(l[0] == q0 && l[1] == q1 && l[2] == q2)) { /* not the reading forward_jacobian() just took */
        const double *ax = self->ax, *ay = self->ay, *la = self->la, *bias = self->bias;
        double t0 = q0 + bias[0], t1 = q1 + bias[1], t2 = q2 + bias[2];
        double c0, s0, c1, s1, c2, s2;
        if (trig(t0, &c0, &s0) < 0 || trig(t1, &c1, &s1) < 0 || trig(t2, &c2, &s2) < 0)
            return NULL;
        bx0 = ax[0] + la[0] * c0, by0 = ay[0] + la[0] * s0;
        bx1 = ax[1] + la[1] * c1, by1 = ay[1] + la[1] * s1;
        bx2 = ax[2] + la[2] * c2, by2 = ay[2] + la[2] * s2;
    }
    double r[3];
    if (miss(bx1, by1, lb2[1], bx2, by2, lb2[2], bx0, by0, lb2[0], x, y, &r[0]) < 0
        || miss(bx2, by2, lb2[2], bx0, by0, lb2[0], bx1, by1, lb2[1], x, y, &r[1]) < 0
        || miss(bx0, by0, lb2[0], bx1, by1, lb2[1], bx2, by2, lb2[2], x, y, &r[2]) < 0)
        return NULL;
    return tuple_of(3, r);
}

#define TWO_PI (2.0 * 3.141592653589793)

/* Estimator.update's numerics */
static PyObject *Kin_update(Kin *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (fastargs("update", nargs, 7) < 0)
        return NULL;
    PyObject *qo = args[0], *prev = args[1], *wo = args[2], *dto = args[3];
    double q[3], w[3], period, alpha, tau;
    if (three(qo, q, "q") < 0 || three(wo, w, "w") < 0 || as_double(args[4], &period) < 0
        || as_double(args[5], &alpha) < 0 || as_double(args[6], &tau) < 0)
        return NULL;
    double x, y, S[6], margin;
    if (fj(self, q[0], q[1], q[2], &x, &y, S, &margin) < 0)
        return NULL;
    PyObject *qd;
    if (prev != Py_None) {
        double p[3], h;
        if (three(prev, p, "prev") < 0)
            return NULL;
        if (dto == Py_None) {
            h = period;
        } else {
            double dt;
            if (as_double(dto, &dt) < 0)
                return NULL;
            h = dt != 0.0 ? dt : period; /* dt or period */
        }
        double inv_h;
        DIV(inv_h, 1.0, h);
        double a;
        if (fabs(h - period) <= 1e-9)
            a = alpha;
        else
            DIV(a, h, h + tau);
        double d[3] = {q[0] - p[0], q[1] - p[1], q[2] - p[2]};
        for (int i = 0; i < 3; i++) {
            if (!(-3.141592653589793 < d[i] && d[i] < 3.141592653589793)) {
                double r;
                if (py_round(d[i] / TWO_PI, &r) < 0)
                    return NULL;
                d[i] -= TWO_PI * r;
            }
        }
        for (int i = 0; i < 3; i++)
            w[i] += a * (d[i] * inv_h - w[i]);
        qd = tuple_of(3, w);
        if (qd == NULL)
            return NULL;
    } else {
        Py_INCREF(wo);
        qd = wo;
    }
    double s00 = S[0], s01 = S[1], s10 = S[2], s11 = S[3], s20 = S[4], s21 = S[5];
    double m00 = s00 * s00 + s10 * s10 + s20 * s20;
    double m01 = s00 * s01 + s10 * s11 + s20 * s21;
    double m11 = s01 * s01 + s11 * s11 + s21 * s21;
    double b0 = s00 * w[0] + s10 * w[1] + s20 * w[2];
    double b1 = s01 * w[0] + s11 * w[1] + s21 * w[2];
    double den = m00 * m11 - m01 * m01;
    if (den == 0.0) {
        Py_DECREF(qd);
        zero_division();
        return NULL;
    }
    double idet = 1.0 / den;
    PyObject *items[7] = {PyFloat_FromDouble(x), PyFloat_FromDouble(y),
                          PyFloat_FromDouble((m11 * b0 - m01 * b1) * idet),
                          PyFloat_FromDouble((m00 * b1 - m01 * b0) * idet), tuple_of(6, S),
                          PyFloat_FromDouble(margin), qd};
    return named(self->estimate_type, 7, items);
}

static PyMethodDef Kin_methods[] = {
    {"forward_jacobian", (PyCFunction)(void (*)(void))Kin_forward_jacobian, METH_FASTCALL,
     "forward_jacobian(q0, q1, q2) -> (x, y, S, margin)"},
    {"closure", (PyCFunction)(void (*)(void))Kin_closure, METH_FASTCALL, "closure(q0, q1, q2, x, y) -> (r1, r2, r3)"},
    {"update", (PyCFunction)(void (*)(void))Kin_update, METH_FASTCALL,
     "update(q, prev, w, dt, period, alpha, tau) -> Estimate"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject KinType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rpmctl._cycle.Kin",
    .tp_basicsize = sizeof(Kin),
    .tp_dealloc = (destructor)Kin_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "CycleKinematics' forward_jacobian and closure, and Estimator.update, compiled",
    .tp_methods = Kin_methods,
    .tp_new = Kin_new,
};

/* ---------------------------------------------------------------- TaskPD.compute */
static PyObject *pd(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    if (fastargs("pd", nargs, 7) < 0)
        return NULL;
    PyObject *est = args[0], *gains = args[5], *out_type = args[6];
    if (!PyTuple_Check(est) || PyTuple_GET_SIZE(est) < 5) {
        PyErr_SetString(PyExc_TypeError, "pd(): est must be an Estimate");
        return NULL;
    }
    if (!PyTuple_Check(gains) || PyTuple_GET_SIZE(gains) != 7) {
        PyErr_SetString(PyExc_TypeError, "pd(): gains must be a tuple of 7 floats");
        return NULL;
    }
    if (!PyType_Check(out_type) || !PyType_IsSubtype((PyTypeObject *)out_type, &PyTuple_Type)) {
        PyErr_SetString(PyExc_TypeError, "pd(): output_type must be a tuple subclass (a NamedTuple)");
        return NULL;
    }
    double rx, ry, rvx, rvy, ex_, ey_, evx, evy, g[7], S[6];
    if (as_double(args[1], &rx) < 0 || as_double(args[2], &ry) < 0 || as_double(args[3], &rvx) < 0
        || as_double(args[4], &rvy) < 0 || as_double(PyTuple_GET_ITEM(est, 0), &ex_) < 0
        || as_double(PyTuple_GET_ITEM(est, 1), &ey_) < 0 || as_double(PyTuple_GET_ITEM(est, 2), &evx) < 0
        || as_double(PyTuple_GET_ITEM(est, 3), &evy) < 0)
        return NULL;
    for (int i = 0; i < 7; i++)
        if (as_double(PyTuple_GET_ITEM(gains, i), &g[i]) < 0)
            return NULL;
    PyObject *So = PyTuple_GET_ITEM(est, 4);
    if (!PyTuple_Check(So) || PyTuple_GET_SIZE(So) != 6) {
        PyErr_SetString(PyExc_TypeError, "pd(): est.S must be a 6-tuple");
        return NULL;
    }
    for (int i = 0; i < 6; i++)
        if (as_double(PyTuple_GET_ITEM(So, i), &S[i]) < 0)
            return NULL;
    double ex = rx - ex_, ey = ry - ey_;
    double fx = g[0] * ex + g[2] * (rvx - evx);
    double fy = g[1] * ey + g[3] * (rvy - evy);
    double s00 = S[0], s01 = S[1], s10 = S[2], s11 = S[3], s20 = S[4], s21 = S[5];
    double m00 = s00 * s00 + s10 * s10 + s20 * s20;
    double m01 = s00 * s01 + s10 * s11 + s20 * s21;
    double m11 = s01 * s01 + s11 * s11 + s21 * s21;
    double idet;
    DIV(idet, 1.0, m00 * m11 - m01 * m01);
    double gx = (m11 * fx - m01 * fy) * idet;
    double gy = (m00 * fy - m01 * fx) * idet;
    double t[3] = {s00 * gx + s01 * gy, s10 * gx + s11 * gy, s20 * gx + s21 * gy};
    double r0, r1, r2;
    DIV(r0, fabs(t[0]), g[4]);
    DIV(r1, fabs(t[1]), g[5]);
    DIV(r2, fabs(t[2]), g[6]);
    /* max(r0, r1, r2): Python's max keeps the first unless a later one is greater */
    double r = r0;
    if (r1 > r)
        r = r1;
    if (r2 > r)
        r = r2;
    double s = 1.0;
    int saturated = 0;
    if (r > 1.0) {
        s = 1.0 / r;
        t[0] = t[0] * s, t[1] = t[1] * s, t[2] = t[2] * s;
        saturated = 1;
    }
    PyObject *sat = saturated ? Py_True : Py_False;
    Py_INCREF(sat);
    PyObject *items[7] = {tuple_of(3, t),          PyFloat_FromDouble(fx), PyFloat_FromDouble(fy),
                          PyFloat_FromDouble(ex),  PyFloat_FromDouble(ey), PyFloat_FromDouble(s), sat};
    return named(out_type, 7, items);
}

static PyMethodDef methods[] = {
    {"pd", (PyCFunction)(void (*)(void))pd, METH_FASTCALL,
     "pd(est, rx, ry, rvx, rvy, gains, output_type) -> ControlOutput (TaskPD.compute)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cycle", NULL, -1, methods};

PyMODINIT_FUNC PyInit__cycle(void)
{
    if (PyType_Ready(&KinType) < 0)
        return NULL;
    PyObject *math = PyImport_ImportModule("math");
    if (math == NULL)
        return NULL;
    hypot_fn = PyObject_GetAttrString(math, "hypot");
    Py_DECREF(math);
    if (hypot_fn == NULL)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&KinType);
    if (PyModule_AddObject(m, "Kin", (PyObject *)&KinType) < 0) { /* (steals the reference on success only) */
        Py_DECREF(&KinType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "PROTOCOL", PROTOCOL) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
