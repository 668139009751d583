/* One RK4 step of the simulator's closed-chain dynamics, compiled.
 *
 * The same arithmetic as RobotPhysics._eval, RobotPhysics.step and
 * RobotPhysics._update_joints in physics.py, operation for operation and in the same order,
 * so that a step here gives the same doubles as the Python code (built with
 * -ffp-contract=off: no fused multiply-add; sqrt is exact and tanh / atan2 are the same libm
 * calls Python's math module makes).  tests/test_physics.py compares the two bit for bit.
 * physics.py is the documented model; this file is only its faster form and falls back to
 * it when it is not built.
 *
 * make(constants, point_mass) -> capsule
 *     constants: three tuples (ax, ay, la, mode, la^2 - lb^2, 1 / (2 la), -la, J la, J lb^2,
 *     J, b, fc, 1 / eps), physics.py's _kc.
 * step(model, x, y, vx, vy, tau0, tau1, tau2, dt, th0, th1, th2)
 *     -> (x, y, vx, vy, work_in increment, work_friction increment, th0, th1, th2, w0, w1, w2)
 *     or (None, x, y) when a chain cannot close at a point (x, y) RK4 evaluates (nothing moves),
 *     or (False, x, y, vx, vy, work_in increment, work_friction increment, n, th0, th1, th2,
 *     w0, w1, w2) when chain n cannot close at the new state: the Python code has taken the
 *     state, and the angles and rates of the chains before n, before it finds out.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>

#if defined(FLT_EVAL_METHOD) && FLT_EVAL_METHOD != 0
#error "doubles evaluated at a wider precision (x87): not Python's arithmetic; the Python form runs instead"
#endif

/* what physics.py expects of this module (the arguments and the tuples above) */
#define PROTOCOL 1

#define NCHAIN 3
#define NK 13

typedef struct {
    double k[NCHAIN][NK];
    double point_mass;
} model_t;

static const char *CAPSULE = "rpmctl_hal.sim._physics.model";

static void free_model(PyObject *cap)
{
    PyMem_Free(PyCapsule_GetPointer(cap, CAPSULE));
}

static PyObject *make(PyObject *self, PyObject *args)
{
    PyObject *kc;
    double pm;
    if (!PyArg_ParseTuple(args, "Od", &kc, &pm))
        return NULL;
    PyObject *seq = PySequence_Fast(kc, "constants must be a sequence");
    if (seq == NULL)
        return NULL;
    if (PySequence_Fast_GET_SIZE(seq) != NCHAIN) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "three chains expected");
        return NULL;
    }
    model_t *m = PyMem_Malloc(sizeof(model_t));
    if (m == NULL) {
        Py_DECREF(seq);
        return PyErr_NoMemory();
    }
    for (int i = 0; i < NCHAIN; i++) {
        PyObject *row = PySequence_Fast(PySequence_Fast_GET_ITEM(seq, i), "a chain's constants must be a sequence");
        if (row == NULL || PySequence_Fast_GET_SIZE(row) != NK) {
            if (row != NULL) {
                PyErr_SetString(PyExc_ValueError, "13 constants per chain expected");
                Py_DECREF(row);
            }
            PyMem_Free(m);
            Py_DECREF(seq);
            return NULL;
        }
        for (int j = 0; j < NK; j++) {
            double v = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(row, j));
            if (v == -1.0 && PyErr_Occurred()) {
                Py_DECREF(row);
                PyMem_Free(m);
                Py_DECREF(seq);
                return NULL;
            }
            m->k[i][j] = v;
        }
        Py_DECREF(row);
    }
    Py_DECREF(seq);
    m->point_mass = pm;
    PyObject *cap = PyCapsule_New(m, CAPSULE, free_model);
    if (cap == NULL)
        PyMem_Free(m);
    return cap;
}

/* RobotPhysics._eval; returns 0, or -1 if a chain cannot close. */
static int eval(const model_t *m, double x, double y, double vx, double vy, const double *tau,
                double *out)
{
    double m00 = m->point_mass, m11 = m->point_mass;
    double m01 = 0.0, fx = 0.0, fy = 0.0, p_in = 0.0, p_fr = 0.0;
    for (int i = 0; i < NCHAIN; i++) {
        const double *k = m->k[i];
        double ax = k[0], ay = k[1], la = k[2], mode = k[3], d2 = k[4], h2la = k[5], nla = k[6];
        double Jla = k[7], Jlb2 = k[8], J = k[9], visc = k[10], coul = k[11], ieps = k[12];
        double t = tau[i];
        double rx = x - ax;
        double ry = y - ay;
        double L2 = rx * rx + ry * ry;
        if (!(L2 > 0.0)) /* O on the base joint (Python: the same test) */
            return -1;
        double Ac = (d2 + L2) * h2la;
        double iL2 = 1.0 / L2;
        double a = Ac * iL2;
        double b2 = iL2 - a * a;
        if (!(b2 > 0.0))
            return -1;
        double b = mode * sqrt(b2);
        double ct = rx * a - ry * b;
        double st = ry * a + rx * b;
        double bL2 = b * L2;
        double kk = 1.0 / (nla * bL2);
        double s0 = (rx - la * ct) * kk;
        double s1 = (ry - la * st) * kk;
        double w = s0 * vx + s1 * vy;
        double wb = (ct * vx + st * vy) / bL2;
        double Jconv = (Jla * (Ac - la) * w * w + Jlb2 * wb * wb) * kk;
        double fr = visc * w + coul * tanh(w * ieps);
        double Js0 = J * s0;
        double Js1 = J * s1;
        m00 += Js0 * s0;
        m01 += Js0 * s1;
        m11 += Js1 * s1;
        double g = t - fr - Jconv;
        fx += s0 * g;
        fy += s1 * g;
        p_in += w * t;
        p_fr += w * fr;
    }
    double idet = 1.0 / (m00 * m11 - m01 * m01);
    out[0] = (m11 * fx - m01 * fy) * idet;
    out[1] = (m00 * fy - m01 * fx) * idet;
    out[2] = p_in;
    out[3] = p_fr;
    return 0;
}

static PyObject *cannot_close(double x, double y)
{
    return Py_BuildValue("(Odd)", Py_None, x, y);
}

static PyObject *step(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError, "step() takes 12 arguments");
        return NULL;
    }
    const model_t *m = PyCapsule_GetPointer(args[0], CAPSULE);
    if (m == NULL)
        return NULL;
    double v[11];
    for (int i = 0; i < 11; i++) {
        v[i] = PyFloat_AsDouble(args[i + 1]);
        if (v[i] == -1.0 && PyErr_Occurred())
            return NULL;
    }
    double x = v[0], y = v[1], vx = v[2], vy = v[3];
    double tau[3] = {v[4], v[5], v[6]};
    double dt = v[7];
    double prev[3] = {v[8], v[9], v[10]};
    double e1[4], e2[4], e3[4], e4[4];

    if (eval(m, x, y, vx, vy, tau, e1))
        return cannot_close(x, y);
    double h = 0.5 * dt;
    double x2 = x + h * vx, y2 = y + h * vy, vx2 = vx + h * e1[0], vy2 = vy + h * e1[1];
    if (eval(m, x2, y2, vx2, vy2, tau, e2))
        return cannot_close(x2, y2);
    double x3 = x + h * vx2, y3 = y + h * vy2, vx3 = vx + h * e2[0], vy3 = vy + h * e2[1];
    if (eval(m, x3, y3, vx3, vy3, tau, e3))
        return cannot_close(x3, y3);
    double x4 = x + dt * vx3, y4 = y + dt * vy3, vx4 = vx + dt * e3[0], vy4 = vy + dt * e3[1];
    if (eval(m, x4, y4, vx4, vy4, tau, e4))
        return cannot_close(x4, y4);
    double s = dt / 6.0;
    double nx = x + s * (vx + 2.0 * vx2 + 2.0 * vx3 + vx4);
    double ny = y + s * (vy + 2.0 * vy2 + 2.0 * vy3 + vy4);
    double nvx = vx + s * (e1[0] + 2.0 * e2[0] + 2.0 * e3[0] + e4[0]);
    double nvy = vy + s * (e1[1] + 2.0 * e2[1] + 2.0 * e3[1] + e4[1]);
    double win = s * (e1[2] + 2.0 * e2[2] + 2.0 * e3[2] + e4[2]);
    double wfr = s * (e1[3] + 2.0 * e2[3] + 2.0 * e3[3] + e4[3]);

    /* RobotPhysics._update_joints at the new state */
    double th[3], w[3];
    const double two_pi = 2.0 * M_PI;
    for (int i = 0; i < NCHAIN; i++) {
        const double *k = m->k[i];
        double ax = k[0], ay = k[1], la = k[2], mode = k[3], d2 = k[4], h2la = k[5], nla = k[6];
        double rx = nx - ax;
        double ry = ny - ay;
        double L2 = rx * rx + ry * ry;
        double iL2 = 1.0 / L2;
        double a = (d2 + L2) * h2la * iL2;
        double b2 = iL2 - a * a;
        if (!(L2 > 0.0 && b2 > 0.0)) { /* as in Python: the state has moved on, the chains before i too */
            for (int j = i; j < NCHAIN; j++)
                th[j] = w[j] = 0.0;
            return Py_BuildValue("(Oddddddidddddd)", Py_False, nx, ny, nvx, nvy, win, wfr, i, th[0], th[1],
                                 th[2], w[0], w[1], w[2]);
        }
        double b = mode * sqrt(b2);
        double ct = rx * a - ry * b;
        double st = ry * a + rx * b;
        double d = atan2(st, ct) - prev[i];
        if (!(-M_PI < d && d < M_PI))
            d -= two_pi * nearbyint(d / two_pi); /* Python's round(): to nearest, ties to even */
        th[i] = prev[i] + d;
        w[i] = ((rx - la * ct) * nvx + (ry - la * st) * nvy) / (nla * b * L2);
    }
    return Py_BuildValue("(dddddddddddd)", nx, ny, nvx, nvy, win, wfr, th[0], th[1], th[2], w[0], w[1], w[2]);
}

static PyMethodDef methods[] = {
    {"make", make, METH_VARARGS, "make(constants, point_mass) -> model"},
    {"step", (PyCFunction)(void (*)(void))step, METH_FASTCALL, "one RK4 step and the joints at the new state"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_physics", NULL, -1, methods};

PyMODINIT_FUNC PyInit__physics(void)
{
    PyObject *mod = PyModule_Create(&module);
    if (mod != NULL && PyModule_AddIntConstant(mod, "PROTOCOL", PROTOCOL) < 0) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
