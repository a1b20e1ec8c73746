/* The sim's per-step arithmetic, compiled: libfranka's command path (command_path.py's
 * CommandPath.apply, the same operations in the same order, one joint at a time, so the
 * torques are numpy's to the bit: each is one correctly rounded IEEE operation, and the
 * build contracts none into a fused multiply-add) and the ground truth's sums of
 * products (panda_sim.py's ground_truth: its energies and powers, the loop's order of
 * terms, which is BLAS's only to rounding). command_path.py and panda_sim.py hold the
 * reference; test_fci_loops compares them.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#include "_buffers.h"  /* kecbf_ros/core/: the glue the compiled loops share */

/* command_path(u, previous, limits, gain, max_delta, out) -> (saturated, rate_limited):
 * out = the torque applied [Nm] (CommandPath.apply: the low-pass where gain < 1, the box
 * |out| <= limits, the rate limit |out - previous| <= max_delta where max_delta > 0); u
 * finite (the sim checks it first) */
static PyObject *py_command_path(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "command_path takes 6 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[4];
    memset(held, 0, sizeof held);
    double gain = PyFloat_AsDouble(args[3]), max_delta = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred() || get_vector(args[0], n, 0, 0, &held[0], "u") < 0 ||
        get_vector(args[1], n, 0, 0, &held[1], "previous") < 0 ||
        get_vector(args[2], n, 0, 0, &held[2], "limits") < 0 ||
        get_vector(args[5], n, 1, 0, &held[3], "out") < 0) {
        release(held, 4);
        return NULL;
    }
    const double *u = data(&held[0]), *previous = data(&held[1]), *limits = data(&held[2]);
    double *out = (double *)held[3].view.buf;
    int saturated = 0, rate_limited = 0;
    double rest = 1.0 - gain;
    for (Py_ssize_t i = 0; i < n; i++) {
        double v = u[i];
        if (gain < 1.0) {
            double filtered = gain * v;  /* gain u + (1 - gain) previous, numpy's order */
            v = filtered + rest * previous[i];
        }
        /* np.minimum(np.maximum(v, -limit), limit) of a finite v */
        double boxed = v < -limits[i] ? -limits[i] : v;
        boxed = boxed > limits[i] ? limits[i] : boxed;
        saturated |= boxed != v;
        double applied = boxed;
        if (max_delta > 0.0) {
            double delta = boxed - previous[i];
            delta = delta < -max_delta ? -max_delta : delta;
            delta = delta > max_delta ? max_delta : delta;
            applied = previous[i] + delta;
            rate_limited |= fabs(applied - boxed) > 1e-12;
        }
        out[i] = applied;
    }
    release(held, 4);
    return Py_BuildValue("(OO)", saturated ? Py_True : Py_False,
                         rate_limited ? Py_True : Py_False);
}

/* truth(dq, armature, qvel, m_qvel, jacobian, total, unmodelled, friction) -> (links'
 * kinetic energy [J], external power [W], unmodelled power [W], rotor energy [J], friction
 * power [W]): ground_truth's sums, dq and the (6, n) jacobian in the joints' order, qvel and
 * m_qvel = M qvel (MuJoCo's, the armature in M) in MuJoCo's, friction None where there is
 * none */
static PyObject *py_truth(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "truth takes 8 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[8];
    memset(held, 0, sizeof held);
    const char *names[] = {"dq", "armature", "qvel", "m_qvel", "jacobian", "total",
                           "unmodelled", "friction"};
    Py_ssize_t counts[] = {n, n, n, n, 6 * n, 6, 6, n};
    for (int i = 0; i < 8; i++) {  /* friction None: there is none */
        if (get_vector(args[i], counts[i], 0, i == 7, &held[i], names[i]) < 0) {
            release(held, 8);
            return NULL;
        }
    }
    const double *dq = data(&held[0]), *armature = data(&held[1]), *qvel = data(&held[2]),
                 *m_qvel = data(&held[3]), *jacobian = data(&held[4]), *total = data(&held[5]),
                 *unmodelled = data(&held[6]), *friction = data(&held[7]);
    double rotor = 0.0, moving = 0.0, friction_power = 0.0, external = 0.0, unknown = 0.0;
    for (Py_ssize_t i = 0; i < n; i++) {
        rotor += armature[i] * (dq[i] * dq[i]);
        moving += qvel[i] * m_qvel[i];
        if (friction) friction_power += dq[i] * friction[i];
    }
    rotor *= 0.5;
    for (int k = 0; k < 6; k++) {  /* the end effector's twist row k, J dq */
        double through = 0.0;
        for (Py_ssize_t j = 0; j < n; j++) through += jacobian[k * n + j] * dq[j];
        external += through * total[k];
        unknown += through * unmodelled[k];
    }
    release(held, 8);
    return Py_BuildValue("(ddddd)", 0.5 * moving - rotor, external, unknown, rotor,
                         friction_power);
}

/* estimate(total, bias, noise, std, alpha, filtered): the wrench estimate's step in place
 * (panda_sim._update_estimate): raw = total + bias + noise std, filtered += alpha (raw -
 * filtered), or filtered = raw where alpha < 0 (no low-pass); numpy's operations, in its
 * order, each rounded once */
static PyObject *py_estimate(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "estimate takes 6 arguments");
        return NULL;
    }
    Arg held[5];
    memset(held, 0, sizeof held);
    double alpha = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred() || get_vector(args[0], 6, 0, 0, &held[0], "total") < 0 ||
        get_vector(args[1], 6, 0, 0, &held[1], "bias") < 0 ||
        get_vector(args[2], 6, 0, 0, &held[2], "noise") < 0 ||
        get_vector(args[3], 6, 0, 0, &held[3], "std") < 0 ||
        get_vector(args[5], 6, 1, 0, &held[4], "filtered") < 0) {
        release(held, 5);
        return NULL;
    }
    const double *total = data(&held[0]), *bias = data(&held[1]), *noise = data(&held[2]),
                 *std = data(&held[3]);
    double *filtered = (double *)held[4].view.buf;
    for (int k = 0; k < 6; k++) {
        double loaded = total[k] + bias[k], noisy = noise[k] * std[k];
        double raw = loaded + noisy;
        if (alpha >= 0.0) {
            double change = alpha * (raw - filtered[k]);
            filtered[k] = filtered[k] + change;
        } else {
            filtered[k] = raw;
        }
    }
    release(held, 5);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"estimate", (PyCFunction)(void (*)(void))py_estimate, METH_FASTCALL,
     "panda_sim._update_estimate's step in place, compiled"},
    {"truth", (PyCFunction)(void (*)(void))py_truth, METH_FASTCALL,
     "panda_sim.ground_truth's sums, compiled"},
    {"command_path", (PyCFunction)(void (*)(void))py_command_path, METH_FASTCALL,
     "command_path.CommandPath.apply's torque and flags, compiled"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fci_loops",
                                    "the sim's per-step arithmetic, compiled", -1, methods};

PyMODINIT_FUNC PyInit__fci_loops(void) {
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    PyModule_AddIntConstant(m, "MAX_JOINTS", MAX_JOINTS);
    return m;
}
