/* The solvers' inner loops, compiled: boxed.py's convex least change and most braking
 * torque (projected Newton on the box, the safeguarded Newton search on the multiplier)
 * and qp.py's projection onto a convex quadric (the same search, in Cholesky factors of
 * I + lam P instead of P's eigenbasis): the same steps as the Python, in C loops over the
 * n joints instead of some thirty numpy calls an iteration. The Python modules hold the
 * reference and, in their docstrings, the method; the constants are passed in from there,
 * so the two cannot drift apart. test_loops compares them on random problems.
 *
 * The condition is value(u) = 1/2 u'Pu + b'u + e + kappa/2 max(0, d'u)^2 (conditions.py),
 * P (n, n) row-major or absent, d absent where kappa = 0. Return codes: KERNEL_OK (out
 * holds the answer), KERNEL_BRAKING (the search saw no feasible point: out holds the
 * braking torque given), KERNEL_SINGULAR (a face's Newton matrix was exactly singular,
 * where np.linalg.solve raises LinAlgError), KERNEL_NOT_FINITE (an input or an iterate
 * was not finite) and KERNEL_NOT_DEFINITE (a Cholesky factor failed): the caller then
 * runs the Python reference, whose IEEE semantics and eigendecomposition then decide.
 *
 * Beside them, small helpers a step calls many times (compiled.py): f64, the finite and
 * box checks, max_abs, D and D^-1 made symmetric, and the velocity rate limiter
 * (elementwise, numpy's bits); the paper's closed form (continuous.py), its products
 * taken with numpy's own dot (its C API), so numpy's bits too; and a contact point's
 * barrier row (contact_energy.py), the projection onto 1-3 rows (qp.py) and the stack's
 * closing step (stacking.py), in plain loops, so their numbers within rounding; a plane
 * alone in a box (boxed.py's linear least change), the stack's whole tangent-plane step
 * (stacking.py) and the node's default step (default_step.py), each with numpy's own
 * products where the Python has them, so the Python's bits.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define NPY_NO_DEPRECATED_API NPY_2_0_API_VERSION
#include <numpy/arrayobject.h>

#include "_buffers.h"
#define KERNEL_OK 0
#define KERNEL_BRAKING 1
#define KERNEL_SINGULAR -1
#define KERNEL_NOT_FINITE -2
#define KERNEL_NOT_DEFINITE -3

typedef struct {
    double newton_steps, armijo, smallest_step;  /* minimize_on_box */
    double root_steps, root_tolerance, gate_tolerance, bracket_growth;  /* the search */
} Constants;

typedef struct {
    int n;
    const double *P, *b, *d;  /* P, d may be NULL (b too, in scaled_value) */
    double e, kappa;
} Condition;

typedef struct {  /* alpha/2 ||u - u_nom||^2 + lam value(u) */
    const Condition *c;
    const double *u_nom;  /* NULL where alpha = 0 */
    double alpha, lam;
} Objective;

static double dot(int n, const double *x, const double *y) {
    double s = 0.0;
    for (int i = 0; i < n; i++) s += x[i] * y[i];
    return s;
}

static double quadratic(int n, const double *P, const double *u) {  /* u'Pu */
    double q = 0.0;
    for (int i = 0; i < n; i++) q += u[i] * dot(n, P + i * n, u);
    return q;
}

/* scale/2 u'Pu + b'u + e + kappa/2 max(0, d'u)^2, P and b absent where NULL: the condition's
 * value at scale 1, the hold terms' at scale the hold */
static double scaled_value(const Condition *c, double scale, const double *u) {
    int n = c->n;
    double v = (c->b ? dot(n, c->b, u) : 0.0) + c->e;
    if (c->P) v += 0.5 * scale * quadratic(n, c->P, u);
    if (c->kappa > 0.0) {
        double p = dot(n, c->d, u);
        p = p > 0.0 ? p : 0.0;  /* Python's max(0.0, p), NaN included */
        v += 0.5 * c->kappa * p * p;
    }
    return v;
}

static double condition_value(const Condition *c, const double *u) {
    return scaled_value(c, 1.0, u);
}

static void condition_gradient(const Condition *c, const double *u, double *g) {
    int n = c->n;
    for (int i = 0; i < n; i++) g[i] = c->b[i] + (c->P ? dot(n, c->P + i * n, u) : 0.0);
    if (c->kappa > 0.0) {
        double p = dot(n, c->d, u);
        if (p > 0.0)
            for (int i = 0; i < n; i++) g[i] += c->kappa * p * c->d[i];
    }
}

/* The condition's Hessian at u into H (n x n); 0 where it is zero (linear there). */
static int condition_hessian(const Condition *c, const double *u, double *H) {
    int n = c->n, has = 0;
    if (c->P) {
        memcpy(H, c->P, sizeof(double) * n * n);
        has = 1;
    } else {
        memset(H, 0, sizeof(double) * n * n);
    }
    if (c->kappa > 0.0 && dot(n, c->d, u) > 0.0) {
        for (int i = 0; i < n; i++)
            for (int j = 0; j < n; j++) H[i * n + j] += c->kappa * c->d[i] * c->d[j];
        has = 1;
    }
    return has;
}

static double objective_value(const Objective *o, const double *u) {
    double v = o->lam * condition_value(o->c, u);
    if (o->alpha != 0.0) {
        double s = 0.0;
        for (int i = 0; i < o->c->n; i++) {
            double r = u[i] - o->u_nom[i];
            s += r * r;
        }
        v += 0.5 * o->alpha * s;
    }
    return v;
}

static void objective_gradient(const Objective *o, const double *u, double *g) {
    int n = o->c->n;
    condition_gradient(o->c, u, g);
    for (int i = 0; i < n; i++)
        g[i] = o->lam * g[i] + (o->alpha != 0.0 ? o->alpha * (u[i] - o->u_nom[i]) : 0.0);
}

static int objective_hessian(const Objective *o, const double *u, double *H) {
    int n = o->c->n, has = condition_hessian(o->c, u, H);
    for (int k = 0; k < n * n; k++) H[k] *= o->lam;
    if (o->alpha != 0.0) {
        for (int i = 0; i < n; i++) H[i * n + i] += o->alpha;
        has = 1;
    }
    return has;
}

static double clip1(double x, double lo, double hi) {
    double v = x < lo ? lo : x;
    return v > hi ? hi : v;
}

static double max_abs(int n, const double *x) {
    double m = 0.0;
    for (int i = 0; i < n; i++) {
        double a = fabs(x[i]);
        if (a > m) m = a;
    }
    return m;
}

static int all_finite(int n, const double *x) {
    for (int i = 0; i < n; i++)
        if (!isfinite(x[i])) return 0;
    return 1;
}

/* x with A x = rhs, A (k x k, row-major, overwritten), by Gaussian elimination with
 * partial pivoting (as LAPACK's dgesv); KERNEL_SINGULAR at an exactly zero pivot. */
static int solve(int k, double *A, double *rhs, double *x) {
    for (int col = 0; col < k; col++) {
        int pivot = col;
        for (int r = col + 1; r < k; r++)
            if (fabs(A[r * k + col]) > fabs(A[pivot * k + col])) pivot = r;
        if (A[pivot * k + col] == 0.0) return KERNEL_SINGULAR;
        if (pivot != col) {
            for (int j = 0; j < k; j++) {
                double t = A[col * k + j];
                A[col * k + j] = A[pivot * k + j];
                A[pivot * k + j] = t;
            }
            double t = rhs[col];
            rhs[col] = rhs[pivot];
            rhs[pivot] = t;
        }
        for (int r = col + 1; r < k; r++) {
            double f = A[r * k + col] / A[col * k + col];
            for (int j = col; j < k; j++) A[r * k + j] -= f * A[col * k + j];
            rhs[r] -= f * rhs[col];
        }
    }
    for (int r = k - 1; r >= 0; r--) {
        double s = rhs[r];
        for (int j = r + 1; j < k; j++) s -= A[r * k + j] * x[j];
        x[r] = s / A[r * k + r];
    }
    return KERNEL_OK;
}

/* s_F = (M_FF)^-1 v_F for the joints in index[0..k), M (n x n). */
static int solve_on(int n, const double *M, const int *index, int k, const double *v,
                    double *s_free) {
    double A[MAX_JOINTS * MAX_JOINTS], rhs[MAX_JOINTS];
    for (int a = 0; a < k; a++) {
        rhs[a] = v[index[a]];
        for (int c = 0; c < k; c++) A[a * k + c] = M[index[a] * n + index[c]];
    }
    return solve(k, A, rhs, s_free);
}

/* boxed.minimize_on_box: x (in: start, out: the minimiser). */
static int minimize_on_box(const Objective *o, const double *lower, const double *upper,
                           double *x, const Constants *k) {
    int n = o->c->n, index[MAX_JOINTS];
    double g[MAX_JOINTS], step[MAX_JOINTS], cand[MAX_JOINTS], s_free[MAX_JOINTS];
    double H[MAX_JOINTS * MAX_JOINTS], projected[MAX_JOINTS];
    for (int i = 0; i < n; i++) x[i] = clip1(x[i], lower[i], upper[i]);
    double fx = objective_value(o, x);
    if (!isfinite(fx)) return KERNEL_NOT_FINITE;
    for (int it = 0; it < (int)k->newton_steps; it++) {
        objective_gradient(o, x, g);
        if (!all_finite(n, g)) return KERNEL_NOT_FINITE;
        for (int i = 0; i < n; i++) projected[i] = x[i] - clip1(x[i] - g[i], lower[i], upper[i]);
        double scale = 1.0 + max_abs(n, x) + max_abs(n, g), pmax = max_abs(n, projected);
        if (pmax <= 1e-13 * scale) return KERNEL_OK;
        double eps = 1e-9 * scale < pmax ? 1e-9 * scale : pmax;
        int free = 0;
        for (int i = 0; i < n; i++) {
            int held = (x[i] <= lower[i] + eps && g[i] > 0.0) ||
                       (x[i] >= upper[i] - eps && g[i] < 0.0);
            if (!held) index[free++] = i;
        }
        if (!free) return KERNEL_OK;
        memset(step, 0, sizeof(double) * n);
        if (!objective_hessian(o, x, H)) {  /* linear: a gradient step */
            for (int a = 0; a < free; a++) step[index[a]] = -g[index[a]];
        } else {
            int rc = solve_on(n, H, index, free, g, s_free);
            if (rc != KERNEL_OK) return rc;
            for (int a = 0; a < free; a++) step[index[a]] = -s_free[a];
        }
        double t = 1.0, fc;
        for (;;) {
            double descent = 0.0;
            for (int i = 0; i < n; i++) {
                cand[i] = clip1(x[i] + t * step[i], lower[i], upper[i]);
                descent += g[i] * (cand[i] - x[i]);
            }
            fc = objective_value(o, cand);
            if (!isfinite(fc)) return KERNEL_NOT_FINITE;
            if (fc <= fx + k->armijo * descent) break;
            t *= 0.5;
            if (t < k->smallest_step) return KERNEL_OK;
        }
        int same = 1;
        for (int i = 0; i < n; i++) same &= cand[i] == x[i];
        if (same) return KERNEL_OK;
        memcpy(x, cand, sizeof(double) * n);
        fx = fc;
    }
    return KERNEL_OK;
}

/* boxed._convex_least_change: out the answer (KERNEL_OK) or braking (KERNEL_BRAKING). */
static int convex_least_change(const Condition *c, const double *u_nom, const double *lower,
                               const double *upper, const double *clipped,
                               const double *braking, double *out, const Constants *k) {
    int n = c->n, index[MAX_JOINTS], have_hi = 0;
    double x[MAX_JOINTS], x_hi[MAX_JOINTS], g[MAX_JOINTS], H[MAX_JOINTS * MAX_JOINTS];
    double s_free[MAX_JOINTS], K[MAX_JOINTS * MAX_JOINTS];
    double v0 = condition_value(c, clipped);
    condition_gradient(c, clipped, g);
    double gg = dot(n, g, g);
    double lo = 0.0, hi = INFINITY, lam = v0 / (gg > 1e-300 ? gg : 1e-300);
    double tolerance = k->root_tolerance * (fabs(v0) > 1.0 ? fabs(v0) : 1.0);
    if (0.1 * k->gate_tolerance < tolerance) tolerance = 0.1 * k->gate_tolerance;
    if (!isfinite(v0) || !isfinite(lam)) return KERNEL_NOT_FINITE;
    memcpy(x, clipped, sizeof(double) * n);
    for (int it = 0; it < (int)k->root_steps; it++) {
        Objective o = {c, u_nom, 1.0, lam};
        int rc = minimize_on_box(&o, lower, upper, x, k);
        if (rc != KERNEL_OK) return rc;
        double v = condition_value(c, x);
        if (!isfinite(v)) return KERNEL_NOT_FINITE;
        if (v <= 0.0) {
            hi = lam;
            memcpy(x_hi, x, sizeof(double) * n);
            have_hi = 1;
        } else {
            lo = lam;
        }
        if (fabs(v) <= tolerance) {
            memcpy(out, x, sizeof(double) * n);
            return KERNEL_OK;
        }
        condition_gradient(c, x, g);
        int free = 0;
        for (int i = 0; i < n; i++)
            if (x[i] > lower[i] && x[i] < upper[i]) index[free++] = i;
        double slope = 0.0;
        if (free) {
            condition_hessian(c, x, H);  /* zero where linear: K is then I */
            for (int a = 0; a < n * n; a++) K[a] = lam * H[a];
            for (int i = 0; i < n; i++) K[i * n + i] += 1.0;
            rc = solve_on(n, K, index, free, g, s_free);
            if (rc != KERNEL_OK) return rc;
            for (int a = 0; a < free; a++) slope -= g[index[a]] * s_free[a];
        }
        double step = slope < 0.0 ? lam - v / slope : NAN;
        if (!(lo < step && step < hi)) {
            if (isfinite(hi)) {
                step = 0.5 * (lo + hi);
            } else {
                double a = k->bracket_growth * lam, b = k->bracket_growth * lo;
                step = b > a ? b : a;  /* Python's max(a, b): a unless b > a */
            }
        }
        if (step == lam) break;
        lam = step;
    }
    if (!have_hi) {
        memcpy(out, braking, sizeof(double) * n);
        return KERNEL_BRAKING;
    }
    memcpy(out, x_hi, sizeof(double) * n);
    return KERNEL_OK;
}


/* L (lower, row-major) with L L' = A (k x k); KERNEL_NOT_DEFINITE where a pivot is not
 * positive (A not positive definite to rounding). */
static int cholesky(int k, const double *A, double *L) {
    for (int i = 0; i < k; i++) {
        for (int j = 0; j <= i; j++) {
            double s = A[i * k + j];
            for (int m = 0; m < j; m++) s -= L[i * k + m] * L[j * k + m];
            if (i == j) {
                if (!(s > 0.0)) return KERNEL_NOT_DEFINITE;
                L[i * k + i] = sqrt(s);
            } else {
                L[i * k + j] = s / L[j * k + j];
            }
        }
        for (int j = i + 1; j < k; j++) L[i * k + j] = 0.0;
    }
    return KERNEL_OK;
}

static void forward(int k, const double *L, const double *b, double *z) {  /* L z = b */
    for (int i = 0; i < k; i++) {
        double s = b[i];
        for (int m = 0; m < i; m++) s -= L[i * k + m] * z[m];
        z[i] = s / L[i * k + i];
    }
}

static void backward(int k, const double *L, const double *z, double *x) {  /* L' x = z */
    for (int i = k - 1; i >= 0; i--) {
        double s = z[i];
        for (int m = i + 1; m < k; m++) s -= L[m * k + i] * x[m];
        x[i] = s / L[i * k + i];
    }
}

/* qp.project_onto_quadric: argmin ||x - x_nom||^2 s.t. 1/2 x'Px + c'x - offset <= 0, P
 * positive definite, q(x_nom) = g0 > 0. x(lam) = (I + lam P)^-1 (x_nom - lam c); the
 * root of q(x(lam)) by the reference's safeguarded Newton steps, the slope
 * -(Px + c)' (I + lam P)^-1 (Px + c). Returns 1 (met: out on the boundary, or the
 * bracket's feasible end) or 0 (out = argmin q = -P^-1 c violates it too). */
static int project_onto_quadric(int n, const double *x_nom, const double *P, const double *c,
                                double offset, double g0, double tolerance_share,
                                int steps, double *out) {
    double L[MAX_JOINTS * MAX_JOINTS], M[MAX_JOINTS * MAX_JOINTS], r[MAX_JOINTS];
    double z[MAX_JOINTS], x[MAX_JOINTS], y[MAX_JOINTS];
    if (cholesky(n, P, L) != KERNEL_OK) return KERNEL_NOT_DEFINITE;
    forward(n, L, c, z);  /* c'P^-1 c = z'z */
    if (-0.5 * dot(n, z, z) - offset > 0.0) {  /* even argmin q violates it */
        backward(n, L, z, out);
        for (int i = 0; i < n; i++) out[i] = -out[i];
        return all_finite(n, out) ? 0 : KERNEL_NOT_FINITE;
    }
    double tol = tolerance_share * (fabs(g0) > 1.0 ? fabs(g0) : 1.0);
    double lo = 0.0, hi = INFINITY, lam = 0.0;
    for (int it = 0; it < steps; it++) {
        for (int a = 0; a < n * n; a++) M[a] = lam * P[a];
        for (int i = 0; i < n; i++) {
            M[i * n + i] += 1.0;
            r[i] = x_nom[i] - lam * c[i];
        }
        if (cholesky(n, M, L) != KERNEL_OK) return KERNEL_NOT_DEFINITE;
        forward(n, L, r, z);
        backward(n, L, z, x);
        for (int i = 0; i < n; i++) y[i] = dot(n, P + i * n, x) + c[i];
        double g = 0.5 * dot(n, x, y) + 0.5 * dot(n, c, x) - offset;
        forward(n, L, y, z);
        double slope = -dot(n, z, z);
        if (!isfinite(g) || !isfinite(slope)) return KERNEL_NOT_FINITE;
        if (fabs(g) <= tol) {  /* on the boundary, to rounding */
            memcpy(out, x, sizeof(double) * n);
            return 1;
        }
        if (g > 0.0)
            lo = lam;
        else
            hi = lam;
        double step = slope < 0.0 ? lam - g / slope : INFINITY;
        if (!(lo < step && step < hi)) {
            if (isfinite(hi)) {
                step = 0.5 * (lo + hi);
            } else {
                step = 2.0 * lo > 1.0 ? 2.0 * lo : 1.0;
            }
        }
        lam = step;
    }
    if (!isfinite(hi)) {  /* no feasible multiplier seen: argmin q */
        if (cholesky(n, P, L) != KERNEL_OK) return KERNEL_NOT_DEFINITE;
        forward(n, L, c, z);
        backward(n, L, z, out);
        for (int i = 0; i < n; i++) out[i] = -out[i];
        return 0;
    }
    for (int a = 0; a < n * n; a++) M[a] = hi * P[a];  /* the feasible end */
    for (int i = 0; i < n; i++) {
        M[i * n + i] += 1.0;
        r[i] = x_nom[i] - hi * c[i];
    }
    if (cholesky(n, M, L) != KERNEL_OK) return KERNEL_NOT_DEFINITE;
    forward(n, L, r, z);
    backward(n, L, z, out);
    return 1;
}

/* --- Python glue: _buffers.h's buffers, the constants, a condition ----------------- */
static int constants_of(PyObject *tuple, Constants *k) {
    double *fields[] = {&k->newton_steps, &k->armijo, &k->smallest_step, &k->root_steps,
                        &k->root_tolerance, &k->gate_tolerance, &k->bracket_growth};
    if (!PyTuple_Check(tuple) || PyTuple_GET_SIZE(tuple) != 7) {
        PyErr_SetString(PyExc_TypeError, "constants must be a tuple of 7 numbers");
        return -1;
    }
    for (int i = 0; i < 7; i++) {
        *fields[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(tuple, i));
        if (*fields[i] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

/* Shared by both calls: the condition's (P, b, e, d, kappa) from args[0..5). */
static int condition_of(PyObject *const *args, Py_ssize_t n, Arg *held, Condition *c) {
    if (get_vector(args[0], n * n, 0, 1, &held[0], "P") < 0 ||
        get_vector(args[1], n, 0, 0, &held[1], "b") < 0 ||
        get_vector(args[3], n, 0, 1, &held[2], "d") < 0)
        return -1;
    c->n = (int)n;
    c->P = data(&held[0]);
    c->b = data(&held[1]);
    c->d = data(&held[2]);
    c->e = PyFloat_AsDouble(args[2]);
    c->kappa = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred()) return -1;
    if (c->kappa > 0.0 && !c->d) {
        PyErr_SetString(PyExc_TypeError, "d is needed where kappa > 0");
        return -1;
    }
    int finite = isfinite(c->e) && isfinite(c->kappa) && all_finite((int)n, c->b) &&
                 (!c->P || all_finite((int)(n * n), c->P)) && (!c->d || all_finite((int)n, c->d));
    return finite ? 0 : 1;
}

/* convex_least_change(P, b, e, d, kappa, u_nom, lower, upper, clipped, braking, out,
 * constants) -> return code */
static PyObject *py_convex_least_change(PyObject *self, PyObject *const *args,
                                        Py_ssize_t nargs) {
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError, "convex_least_change takes 12 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[1]);
    if (n < 0) return NULL;
    Arg held[8];
    memset(held, 0, sizeof held);
    Condition c;
    Constants k;
    int rc = KERNEL_NOT_FINITE, finite = condition_of(args, n, held, &c);
    const char *names[] = {"u_nom", "lower", "upper", "clipped", "braking"};
    if (finite < 0 || constants_of(args[11], &k) < 0) goto fail;
    for (int i = 0; i < 5; i++)
        if (get_vector(args[5 + i], n, 0, 0, &held[3 + i], names[i]) < 0) goto fail;
    Arg out;
    if (get_vector(args[10], n, 1, 0, &out, "out") < 0) {
        release(&out, 1);
        goto fail;
    }
    int inputs_finite = 1;
    for (int i = 3; i < 8; i++) inputs_finite &= all_finite((int)n, data(&held[i]));
    if (finite == 0 && inputs_finite)
        rc = convex_least_change(&c, data(&held[3]), data(&held[4]), data(&held[5]),
                                 data(&held[6]), data(&held[7]), (double *)out.view.buf, &k);
    PyBuffer_Release(&out.view);
    release(held, 8);
    return PyLong_FromLong(rc);
fail:
    release(held, 8);
    return NULL;
}

/* most_braking(P, b, e, d, kappa, lower, upper, x, constants) -> return code: x (in: the
 * start, out: argmin over the box of the condition) */
static PyObject *py_most_braking(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "most_braking takes 9 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[1]);
    if (n < 0) return NULL;
    Arg held[5];
    memset(held, 0, sizeof held);
    Condition c;
    Constants k;
    int rc = KERNEL_NOT_FINITE, finite = condition_of(args, n, held, &c);
    if (finite < 0 || constants_of(args[8], &k) < 0 ||
        get_vector(args[5], n, 0, 0, &held[3], "lower") < 0 ||
        get_vector(args[6], n, 0, 0, &held[4], "upper") < 0)
        goto fail;
    Arg x;
    if (get_vector(args[7], n, 1, 0, &x, "x") < 0) {
        release(&x, 1);
        goto fail;
    }
    if (finite == 0 && all_finite((int)n, data(&held[3])) && all_finite((int)n, data(&held[4])) &&
        all_finite((int)n, (double *)x.view.buf)) {
        Objective o = {&c, NULL, 0.0, 1.0};
        rc = minimize_on_box(&o, data(&held[3]), data(&held[4]), (double *)x.view.buf, &k);
    }
    PyBuffer_Release(&x.view);
    release(held, 5);
    return PyLong_FromLong(rc);
fail:
    release(held, 5);
    return NULL;
}

/* project_onto_quadric(x_nom, P, c, offset, g0, tolerance_share, steps, out) -> 1 met,
 * 0 not (out: argmin q), NOT_DEFINITE or NOT_FINITE (the caller's reference answers) */
static PyObject *py_project_onto_quadric(PyObject *self, PyObject *const *args,
                                         Py_ssize_t nargs) {
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "project_onto_quadric takes 8 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[4];
    memset(held, 0, sizeof held);
    int rc = KERNEL_NOT_FINITE;
    double offset = PyFloat_AsDouble(args[3]), g0 = PyFloat_AsDouble(args[4]);
    double share = PyFloat_AsDouble(args[5]);
    long steps = PyLong_AsLong(args[6]);
    if (PyErr_Occurred() || get_vector(args[0], n, 0, 0, &held[0], "x_nom") < 0 ||
        get_vector(args[1], n * n, 0, 0, &held[1], "P") < 0 ||
        get_vector(args[2], n, 0, 0, &held[2], "c") < 0 ||
        get_vector(args[7], n, 1, 0, &held[3], "out") < 0) {
        release(held, 4);
        return NULL;
    }
    if (isfinite(offset) && isfinite(g0) && all_finite((int)n, data(&held[0])) &&
        all_finite((int)(n * n), data(&held[1])) && all_finite((int)n, data(&held[2])))
        rc = project_onto_quadric((int)n, data(&held[0]), data(&held[1]), data(&held[2]),
                                  offset, g0, share, (int)steps, (double *)held[3].view.buf);
    release(held, 4);
    return PyLong_FromLong(rc);
}

/* value(P, scale, b, e, d, kappa, u[, lower, upper]) -> scale/2 u'Pu + b'u + e +
 * kappa/2 max(0, d'u)^2: conditions.Condition.value (scale 1) and sampled.HoldTerms'
 * (scale the hold), P, b, d None where absent; with lower and upper, at u clipped into
 * that box first (Box.clip's numbers for finite u, but for the sign of a zero on a tie of
 * 0 and -0, which no sum here can see: each starts from +0). IEEE arithmetic throughout,
 * as the Python's. */
static PyObject *py_value(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 7 && nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "value takes 7 or 9 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[6]);
    if (n < 0) return NULL;
    Arg held[6];
    memset(held, 0, sizeof held);
    double scale = PyFloat_AsDouble(args[1]), e = PyFloat_AsDouble(args[3]);
    double kappa = PyFloat_AsDouble(args[5]);
    if (PyErr_Occurred() || get_vector(args[0], n * n, 0, 1, &held[0], "P") < 0 ||
        get_vector(args[2], n, 0, 1, &held[1], "b") < 0 ||
        get_vector(args[4], n, 0, 1, &held[2], "d") < 0 ||
        get_vector(args[6], n, 0, 0, &held[3], "u") < 0 ||
        (nargs == 9 && (get_vector(args[7], n, 0, 0, &held[4], "lower") < 0 ||
                        get_vector(args[8], n, 0, 0, &held[5], "upper") < 0))) {
        release(held, 6);
        return NULL;
    }
    Condition c = {(int)n, data(&held[0]), data(&held[1]), data(&held[2]), e, kappa};
    if (kappa > 0.0 && !c.d) {
        release(held, 6);
        PyErr_SetString(PyExc_TypeError, "d is needed where kappa > 0");
        return NULL;
    }
    const double *u = data(&held[3]);
    double clipped[MAX_JOINTS];
    if (nargs == 9) {
        if (n > MAX_JOINTS) {
            release(held, 6);
            PyErr_SetString(PyExc_TypeError, "a clipped value takes at most MAX_JOINTS");
            return NULL;
        }
        const double *lower = data(&held[4]), *upper = data(&held[5]);
        for (Py_ssize_t i = 0; i < n; i++) {  /* np.minimum(np.maximum(u, lower), upper) */
            double x = u[i] >= lower[i] ? u[i] : lower[i];  /* a tie keeps u (numpy: the bound) */
            clipped[i] = x <= upper[i] ? x : upper[i];
        }
        u = clipped;
    }
    double v = scaled_value(&c, scale, u);
    release(held, 6);
    return PyFloat_FromDouble(v);
}

/* finite(x) -> True where every number of the float64 buffer x is finite */
static PyObject *py_finite(PyObject *self, PyObject *x) {
    Arg held;
    Py_ssize_t n = get_numbers(x, -1, 0, &held, "x");
    if (n < 0) return NULL;
    int ok = all_finite((int)n, data(&held));
    release(&held, 1);
    return PyBool_FromLong(ok);
}

/* inside(u, lower, upper, slack) -> lower - slack <= u <= upper + slack, every number
 * (False where one is NaN, as numpy's comparisons) */
static PyObject *py_inside(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "inside takes 4 arguments");
        return NULL;
    }
    Arg held[3];
    memset(held, 0, sizeof held);
    double slack = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred()) return NULL;
    /* any count (no buffer of its own): the joints, or OSQP's rows */
    Py_ssize_t n = get_numbers(args[0], -1, 0, &held[0], "u");
    if (n < 0 || get_vector(args[1], n, 0, 0, &held[1], "lower") < 0 ||
        get_vector(args[2], n, 0, 0, &held[2], "upper") < 0) {
        release(held, 3);
        return NULL;
    }
    const double *u = data(&held[0]), *lower = data(&held[1]), *upper = data(&held[2]);
    int ok = 1;
    for (Py_ssize_t i = 0; i < n && ok; i++)
        ok = u[i] <= upper[i] + slack && u[i] >= lower[i] - slack;
    release(held, 3);
    return PyBool_FromLong(ok);
}

/* symmetric(upper, out): out (n x n) the symmetric matrix of upper's upper triangle
 * (Pinocchio's crba and computeMinverse fill only that); upper may be any strided float64
 * n x n array (Eigen's buffers are column-major) */
static PyObject *py_symmetric(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "symmetric takes 2 arguments");
        return NULL;
    }
    Py_buffer in, out;
    if (PyObject_GetBuffer(args[0], &in, PyBUF_STRIDES | PyBUF_FORMAT) < 0) return NULL;
    if (PyObject_GetBuffer(args[1], &out, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&in);
        return NULL;
    }
    int ok = in.ndim == 2 && in.shape[0] == in.shape[1] && in.shape[0] <= MAX_JOINTS &&
             strcmp(in.format ? in.format : "B", "d") == 0 &&
             strcmp(out.format ? out.format : "B", "d") == 0 &&
             out.len == in.shape[0] * in.shape[0] * (Py_ssize_t)sizeof(double);
    if (!ok) {
        PyBuffer_Release(&in);
        PyBuffer_Release(&out);
        PyErr_SetString(PyExc_TypeError, "symmetric takes an n x n float64 matrix (n <= 32) "
                                         "and an n x n C-contiguous float64 output");
        return NULL;
    }
    Py_ssize_t n = in.shape[0], rs = in.strides[0], cs = in.strides[1];
    double *o = (double *)out.buf;
    const char *base = (const char *)in.buf;
    for (Py_ssize_t i = 0; i < n; i++)
        for (Py_ssize_t j = i; j < n; j++) {
            double v;
            memcpy(&v, base + i * rs + j * cs, sizeof v);
            o[i * n + j] = o[j * n + i] = v;
        }
    PyBuffer_Release(&in);
    PyBuffer_Release(&out);
    Py_RETURN_NONE;
}

/* hold_projection(A, hold, c, offset, w_nom, tolerance_share, steps, out) ->
 * (code, g0, hold_nominal, g, hold_energy): sampled.solve_sampled's hold condition
 * G(w) = hold/2 w'Aw + c'w - offset at w_nom, and where it is violated its projection
 * (project_onto_quadric with P = hold A) into out with G and the hold energy there.
 * code 0: G(w_nom) <= 0 (out untouched), 1: projected, 2: even argmin G violates it (out
 * that argmin), < 0: the caller's reference answers (NOT_DEFINITE, NOT_FINITE). */
static PyObject *py_hold_projection(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "hold_projection takes 8 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[2]);
    if (n < 0) return NULL;
    Arg held[4];
    memset(held, 0, sizeof held);
    double hold = PyFloat_AsDouble(args[1]), offset = PyFloat_AsDouble(args[3]);
    double share = PyFloat_AsDouble(args[5]);
    long steps = PyLong_AsLong(args[6]);
    if (PyErr_Occurred() || get_vector(args[0], n * n, 0, 0, &held[0], "A") < 0 ||
        get_vector(args[2], n, 0, 0, &held[1], "c") < 0 ||
        get_vector(args[4], n, 0, 0, &held[2], "w_nom") < 0 ||
        get_vector(args[7], n, 1, 0, &held[3], "out") < 0) {
        release(held, 4);
        return NULL;
    }
    const double *A = data(&held[0]), *c = data(&held[1]), *w_nom = data(&held[2]);
    double *out = (double *)held[3].view.buf;
    int code = KERNEL_NOT_FINITE;
    double g0 = NAN, hold_nominal = NAN, g = NAN, hold_w = NAN;
    if (isfinite(hold) && isfinite(offset) && all_finite((int)(n * n), A) &&
        all_finite((int)n, c) && all_finite((int)n, w_nom)) {
        hold_nominal = 0.5 * hold * quadratic((int)n, A, w_nom);
        g0 = hold_nominal + dot((int)n, c, w_nom) - offset;
        if (g0 <= 0.0) {
            code = 0;
        } else {
            double P[MAX_JOINTS * MAX_JOINTS];
            for (int a = 0; a < n * n; a++) P[a] = hold * A[a];
            int rc = project_onto_quadric((int)n, w_nom, P, c, offset, g0, share, (int)steps,
                                          out);
            if (rc == 0 || rc == 1) {
                hold_w = 0.5 * hold * quadratic((int)n, A, out);
                g = hold_w + dot((int)n, c, out) - offset;
                code = rc == 1 ? 1 : 2;
            } else {
                code = rc;
            }
        }
    }
    release(held, 4);
    return Py_BuildValue("(idddd)", code, g0, hold_nominal, g, hold_w);
}

/* velocity_limited(dq, last, a_max, dt, out): the velocity rate limiter's step
 * (rate_limit.VelocityRateLimiter.limited): out = last + clip(dq - last, -dt a_max,
 * dt a_max), dq itself on a joint whose a_max is 0; elementwise, each operation rounded
 * once in numpy's order, so numpy's numbers to the bit */
static PyObject *py_velocity_limited(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "velocity_limited takes 5 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[4];
    memset(held, 0, sizeof held);
    double dt = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred() || get_vector(args[0], n, 0, 0, &held[0], "dq") < 0 ||
        get_vector(args[1], n, 0, 0, &held[1], "last") < 0 ||
        get_vector(args[2], n, 0, 0, &held[2], "a_max") < 0 ||
        get_vector(args[4], n, 1, 0, &held[3], "out") < 0) {
        release(held, 4);
        return NULL;
    }
    const double *dq = data(&held[0]), *last = data(&held[1]), *a_max = data(&held[2]);
    double *out = (double *)held[3].view.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        double step = dt * a_max[i], change = dq[i] - last[i];
        change = change < -step ? -step : change;  /* np.maximum, np.minimum of finite */
        change = change > step ? step : change;
        out[i] = a_max[i] > 0.0 ? last[i] + change : dq[i];
    }
    release(held, 4);
    Py_RETURN_NONE;
}

/* max_abs(x) -> the largest |x_i| of any number of float64 (0 for none), NaN where one is
 * NaN: numpy's np.abs(x).max(initial=0.0), the filter cycle's plausibility checks */
static PyObject *py_max_abs(PyObject *self, PyObject *x) {
    Arg held;
    Py_ssize_t n = get_numbers(x, -1, 0, &held, "x");
    if (n < 0) return NULL;
    const double *v = data(&held);
    double largest = 0.0;
    int nan = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        double a = fabs(v[i]);
        nan |= isnan(a);
        largest = a > largest ? a : largest;
    }
    release(&held, 1);
    return PyFloat_FromDouble(nan ? NAN : largest);
}

/* f64(a) -> a itself where it is a numpy array of aligned, C-contiguous, native float64
 * numbers, else numpy.require(a, float, "CA") (None stays None): compiled.py's f64, which
 * some thirty calls a step make, at a third of its Python's time */
static PyObject *ndarray_type, *numpy_require, *float64_type, *requirements;

static PyObject *py_f64(PyObject *self, PyObject *a) {
    if (a == Py_None) Py_RETURN_NONE;
    if ((PyObject *)Py_TYPE(a) == ndarray_type) {
        Py_buffer view;
        if (PyObject_GetBuffer(a, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) {
            int ok = view.format && strcmp(view.format, "d") == 0 &&
                     ((uintptr_t)view.buf % sizeof(double)) == 0;
            PyBuffer_Release(&view);
            if (ok) {
                Py_INCREF(a);
                return a;
            }
        } else {
            PyErr_Clear();  /* not exportable so (unaligned, strided): numpy's copy below */
        }
    }
    PyObject *args = PyTuple_Pack(3, a, float64_type, requirements);
    if (!args) return NULL;
    PyObject *out = PyObject_CallObject(numpy_require, args);
    Py_DECREF(args);
    return out;
}

/* numpy's own float64 dot of two vectors (DOUBLE_dot, its BLAS ddot): the function
 * ndarray.dot and @ call for two 1-D arrays, so a product taken here has their bits */
static PyArray_DotFunc *numpy_dot;

static double numpy_dot_of(const double *x, const double *y, Py_ssize_t n) {
    double out;
    numpy_dot((char *)x, sizeof(double), (char *)y, sizeof(double), (char *)&out, n, NULL);
    return out;
}

static int in_box(const double *u, const double *lower, const double *upper, Py_ssize_t n) {
    for (Py_ssize_t i = 0; i < n; i++)
        if (!(u[i] <= upper[i] && u[i] >= lower[i])) return 0;
    return 1;
}

#define PAPER_INACTIVE 0
#define PAPER_ACTIVE 1
#define PAPER_OTHER 2

/* paper_closed_form(dq, u_nom, lower, upper, offset, at_rest, out) -> (code, psi_nominal,
 * safety_power, psi, value): continuous.solve_with_condition's two common answers with the
 * closed_form solver, the torque box lower < 0 < upper (upper the torque limits): the
 * nominal where Psi(u_nom) = offset - dq . u_nom >= 0 inside the box (PAPER_INACTIVE), the
 * paper's closed form u_nom + dq Psi / |dq|^2 where it lies in the box (PAPER_ACTIVE); out
 * holds the torque, safety_power = dq . (u - clip(u_nom)), psi = offset - dq . u, and value
 * the condition's at u as the gate values it (Condition.value of conditions.linear(dq,
 * offset): dq . u - offset in the plain loop py_value takes; NaN for PAPER_OTHER). Anything
 * else (at rest, infeasible, the box binding) is PAPER_OTHER, out untouched: the caller
 * runs the Python. The same operations in numpy's order, its dot for every product, so
 * numpy's bits (test_loops) */
static PyObject *py_paper_closed_form(PyObject *self, PyObject *const *args,
                                      Py_ssize_t nargs) {
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "paper_closed_form takes 7 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[5];
    memset(held, 0, sizeof held);
    double offset = PyFloat_AsDouble(args[4]), at_rest = PyFloat_AsDouble(args[5]);
    if (PyErr_Occurred() || get_vector(args[0], n, 0, 0, &held[0], "dq") < 0 ||
        get_vector(args[1], n, 0, 0, &held[1], "u_nom") < 0 ||
        get_vector(args[2], n, 0, 0, &held[2], "lower") < 0 ||
        get_vector(args[3], n, 0, 0, &held[3], "upper") < 0 ||
        get_vector(args[6], n, 1, 0, &held[4], "out") < 0) {
        release(held, 5);
        return NULL;
    }
    const double *dq = data(&held[0]), *u_nom = data(&held[1]);
    const double *lower = data(&held[2]), *upper = data(&held[3]);
    double *out = (double *)held[4].view.buf;
    double applied[MAX_JOINTS], scratch[MAX_JOINTS], u[MAX_JOINTS];
    int code = PAPER_OTHER;
    double psi_nominal = offset - numpy_dot_of(dq, u_nom, n), safety_power = 0.0, psi = 0.0;
    double value = NAN;
    for (Py_ssize_t i = 0; i < n; i++) {  /* np.minimum(np.maximum(u_nom, lower), upper) */
        double a = u_nom[i] >= lower[i] ? u_nom[i] : lower[i];
        applied[i] = a <= upper[i] ? a : upper[i];
    }
    double speed_sq = numpy_dot_of(dq, dq, n);
    if (!(speed_sq < at_rest)) {  /* |dq|^2 below ZERO_VELOCITY^2: at rest, the Python's */
        if (psi_nominal >= 0.0 && in_box(u_nom, lower, upper, n)) {
            code = PAPER_INACTIVE;
            memcpy(u, u_nom, n * sizeof(double));
        } else {
            for (Py_ssize_t i = 0; i < n; i++) scratch[i] = fabs(dq[i]);
            if (!(offset + numpy_dot_of(upper, scratch, n) < 0.0) && psi_nominal < 0.0) {
                double scale = psi_nominal / speed_sq;
                for (Py_ssize_t i = 0; i < n; i++) u[i] = u_nom[i] + dq[i] * scale;
                if (in_box(u, lower, upper, n)) code = PAPER_ACTIVE;
            }
        }
    }
    if (code != PAPER_OTHER) {
        for (Py_ssize_t i = 0; i < n; i++) scratch[i] = u[i] - applied[i];
        safety_power = numpy_dot_of(dq, scratch, n);
        psi = offset - numpy_dot_of(dq, u, n);
        Condition energy = {(int)n, NULL, dq, NULL, -offset, 0.0};
        value = condition_value(&energy, u);
        memcpy(out, u, n * sizeof(double));
    }
    release(held, 5);
    return Py_BuildValue("(idddd)", code, psi_nominal, safety_power, psi, value);
}

/* linear_braking(b, lower, upper, out): the box torque that makes b . u smallest
 * (boxed._linear_braking): each joint at lower where b > 0, at upper where b < 0, else 0
 * clipped into the box; a selection, so numpy's bits */
static void linear_braking_into(Py_ssize_t n, const double *b, const double *lower,
                                const double *upper, double *out) {
    for (Py_ssize_t i = 0; i < n; i++) {
        double zero = 0.0 >= lower[i] ? 0.0 : lower[i];  /* np.minimum(np.maximum(0, l), u) */
        zero = zero <= upper[i] ? zero : upper[i];
        out[i] = b[i] > 0.0 ? lower[i] : (b[i] < 0.0 ? upper[i] : zero);
    }
}

static PyObject *py_linear_braking(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "linear_braking takes 4 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[4];
    memset(held, 0, sizeof held);
    if (get_vector(args[0], n, 0, 0, &held[0], "b") < 0 ||
        get_vector(args[1], n, 0, 0, &held[1], "lower") < 0 ||
        get_vector(args[2], n, 0, 0, &held[2], "upper") < 0 ||
        get_vector(args[3], n, 1, 0, &held[3], "out") < 0) {
        release(held, 4);
        return NULL;
    }
    linear_braking_into(n, data(&held[0]), data(&held[1]), data(&held[2]),
                        (double *)held[3].view.buf);
    release(held, 4);
    Py_RETURN_NONE;
}

/* A new float64 vector of n numbers (NULL with the error); seal makes it read-only. */
static PyArrayObject *new_vector(Py_ssize_t n) {
    npy_intp shape[1] = {n};
    return (PyArrayObject *)PyArray_SimpleNew(1, shape, NPY_DOUBLE);
}

static void seal(PyArrayObject *a) { PyArray_CLEARFLAGS(a, NPY_ARRAY_WRITEABLE); }

/* rate_box(previous, step, limits) -> (lower, upper), two new read-only arrays: what a
 * rate-limited robot can apply next (rate_limit.AppliedTorque.box): lower =
 * clip(previous - step, -limits, limits), upper = clip(previous + step, -limits, limits),
 * limits > 0; elementwise, each operation rounded once in numpy's order, so numpy's bits */
static PyObject *py_rate_box(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "rate_box takes 3 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[2];
    memset(held, 0, sizeof held);
    double step = PyFloat_AsDouble(args[1]);
    if (PyErr_Occurred() || get_vector(args[0], n, 0, 0, &held[0], "previous") < 0 ||
        get_vector(args[2], n, 0, 0, &held[1], "limits") < 0) {
        release(held, 2);
        return NULL;
    }
    PyArrayObject *low_out = new_vector(n), *high_out = new_vector(n);
    if (!low_out || !high_out) {
        Py_XDECREF(low_out);
        Py_XDECREF(high_out);
        release(held, 2);
        return NULL;
    }
    const double *previous = data(&held[0]), *limits = data(&held[1]);
    double *lower = (double *)PyArray_DATA(low_out), *upper = (double *)PyArray_DATA(high_out);
    for (Py_ssize_t i = 0; i < n; i++) {
        double low = previous[i] - step, high = previous[i] + step, limit = limits[i];
        low = low >= -limit ? low : -limit;  /* np.maximum, then np.minimum, of finite */
        lower[i] = low <= limit ? low : limit;
        high = high >= -limit ? high : -limit;
        upper[i] = high <= limit ? high : limit;
    }
    release(held, 2);
    seal(low_out);
    seal(high_out);
    return Py_BuildValue("(NN)", low_out, high_out);
}

/* np.minimum(np.maximum(x, lower), upper) of n numbers into out (which may be x): numpy's
 * rule for each, a NaN of either side propagated, the second operand on a tie (0 and -0:
 * test_loops), so its bits */
static void numpy_clip(Py_ssize_t n, const double *x, const double *lower, const double *upper,
                       double *out) {
    for (Py_ssize_t i = 0; i < n; i++) {
        double m = (x[i] > lower[i] || isnan(x[i])) ? x[i] : lower[i];
        out[i] = (m < upper[i] || isnan(m)) ? m : upper[i];
    }
}

/* clip(x, lower, upper) -> a new array, numpy_clip's (qp.clip) */
static PyObject *py_clip(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "clip takes 3 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[3];
    memset(held, 0, sizeof held);
    if (get_vector(args[0], n, 0, 0, &held[0], "x") < 0 ||
        get_vector(args[1], n, 0, 0, &held[1], "lower") < 0 ||
        get_vector(args[2], n, 0, 0, &held[2], "upper") < 0) {
        release(held, 3);
        return NULL;
    }
    PyArrayObject *out = new_vector(n);
    if (!out) {
        release(held, 3);
        return NULL;
    }
    numpy_clip(n, data(&held[0]), data(&held[1]), data(&held[2]),
               (double *)PyArray_DATA(out));
    release(held, 3);
    return (PyObject *)out;
}

/* boxed._linear_least_change into out: the exact least change of u_nom meeting
 * b . u + e <= 0 in the box (the caller knows phi(0) > 0 and that the box holds a feasible
 * point): the breakpoints lam > 0 where a joint of u_nom - lam b meets a bound, sorted
 * without repeats; phi at each, the first that is <= 0 ends the segment whose root is
 * taken in closed form. The same operations in numpy's order, phi by numpy's own matrix
 * product of the breakpoints' points and b_obj (b's array), the rest by its dot, so
 * numpy's bits (test_loops). 0, or -1 with the error. */
static int linear_least_change_into(PyObject *b_obj, const double *b, double e,
                                    const double *u_nom, const double *lower,
                                    const double *upper, Py_ssize_t n, double *out) {
    double ends[2 * MAX_JOINTS], point[MAX_JOINTS], free_b[MAX_JOINTS];
    int count = 0;
    for (Py_ssize_t i = 0; i < 2 * n; i++) {  /* np.unique of the finite ends > 0 */
        Py_ssize_t j = i % n;
        double end = (u_nom[j] - (i < n ? upper[j] : lower[j])) / b[j];
        if (!(isfinite(end) && end > 0.0)) continue;
        int at = count;
        while (at > 0 && ends[at - 1] > end) at--;
        if (at > 0 && ends[at - 1] == end) continue;
        memmove(ends + at + 1, ends + at, (count - at) * sizeof(double));
        ends[at] = end;
        count++;
    }
    if (count) {
        /* every breakpoint's clipped point, and phi of all of them by ndarray.dot's own
         * product (its BLAS gemv, whose bits of a row depend on the matrix around it) */
        npy_intp shape[2] = {count, n};
        PyArrayObject *points = (PyArrayObject *)PyArray_SimpleNew(2, shape, NPY_DOUBLE);
        PyObject *phi_of = NULL;
        if (points) {
            double *p = (double *)PyArray_DATA(points);
            for (int j = 0; j < count; j++) {
                for (Py_ssize_t i = 0; i < n; i++) p[j * n + i] = u_nom[i] - ends[j] * b[i];
                numpy_clip(n, p + j * n, lower, upper, p + j * n);
            }
            phi_of = PyArray_MatrixProduct2((PyObject *)points, b_obj, NULL);
            Py_DECREF(points);
        }
        if (!phi_of) return -1;
        const double *phi = (const double *)PyArray_DATA((PyArrayObject *)phi_of);
        int k = count - 1;  /* the first phi <= 0, else the last */
        for (int j = 0; j < count; j++)
            if (phi[j] + e <= 0.0) {
                k = j;
                break;
            }
        double phi_start;
        if (k > 0) {
            phi_start = phi[k - 1] + e;
        } else {
            numpy_clip(n, u_nom, lower, upper, point);
            phi_start = numpy_dot_of(point, b, n) + e;
        }
        Py_DECREF(phi_of);
        double start = k > 0 ? ends[k - 1] : 0.0, half = 0.5 * (start + ends[k]);
        int n_free = 0;
        for (Py_ssize_t i = 0; i < n; i++) {
            double middle = u_nom[i] - half * b[i];
            if (middle > lower[i] && middle < upper[i]) free_b[n_free++] = b[i];
        }
        double slope = n_free ? numpy_dot_of(free_b, free_b, n_free) : 0.0;
        double lam = slope > 0.0 ? start + phi_start / slope : ends[k];
        lam = ends[k] < lam ? ends[k] : lam;  /* Python's min(lam, ends[k]) */
        for (Py_ssize_t i = 0; i < n; i++) out[i] = u_nom[i] - lam * b[i];
        numpy_clip(n, out, lower, upper, out);
    } else {
        numpy_clip(n, u_nom, lower, upper, out);
    }
    return 0;
}

/* linear_least_change(b, e, u_nom, lower, upper, out): linear_least_change_into */
static PyObject *py_linear_least_change(PyObject *self, PyObject *const *args,
                                        Py_ssize_t nargs) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "linear_least_change takes 6 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[0]);
    if (n < 0) return NULL;
    Arg held[5];
    memset(held, 0, sizeof held);
    double e = PyFloat_AsDouble(args[1]);
    if (PyErr_Occurred() || get_vector(args[0], n, 0, 0, &held[0], "b") < 0 ||
        get_vector(args[2], n, 0, 0, &held[1], "u_nom") < 0 ||
        get_vector(args[3], n, 0, 0, &held[2], "lower") < 0 ||
        get_vector(args[4], n, 0, 0, &held[3], "upper") < 0 ||
        get_vector(args[5], n, 1, 0, &held[4], "out") < 0) {
        release(held, 5);
        return NULL;
    }
    int rc = linear_least_change_into(args[0], data(&held[0]), e, data(&held[1]),
                                      data(&held[2]), data(&held[3]), n,
                                      (double *)held[4].view.buf);
    release(held, 5);
    if (rc < 0) return NULL;
    Py_RETURN_NONE;
}

/* contact_row(J, dJ, p, mass_inv, coriolis, dq, drift, human_point, uncertainty, r,
 * gamma, limit, c, zero_speed) -> (live, energy, b): contact_energy.contact_row's barrier
 * row r'u <= b of one point (that module's docstring has the method), r into `r`; live 0:
 * the row is void (still, or receding from the person; r untouched). J, dJ (3, n) and
 * mass_inv, coriolis (n, n) row-major; human_point (3,) and uncertainty (n,) or None; c
 * is 1 / the human's mass (0 without it). The same operations as the numpy, in plain
 * loops, so its numbers within rounding (test_contact_energy); a non-finite input gives
 * what IEEE arithmetic gives, as the numpy does, and the gate then decides. */
static void contact_terms(int n, const double *J, const double *dJ, const double *Mi,
                          const double *C, double *JMi, double *lam, double *dlam) {
    double sym[MAX_JOINTS * MAX_JOINTS], JMiS[3 * MAX_JOINTS];
    for (int i = 0; i < 3; i++)  /* JMi = J D^-1 */
        for (int j = 0; j < n; j++) {
            double s = 0.0;
            for (int k = 0; k < n; k++) s += J[i * n + k] * Mi[k * n + j];
            JMi[i * n + j] = s;
        }
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) sym[i * n + j] = C[i * n + j] + C[j * n + i];
    for (int i = 0; i < 3; i++)  /* JMi (C + C') */
        for (int j = 0; j < n; j++) {
            double s = 0.0;
            for (int k = 0; k < n; k++) s += JMi[i * n + k] * sym[k * n + j];
            JMiS[i * n + j] = s;
        }
    double lower[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            lam[i * 3 + j] = dot(n, JMi + i * n, J + j * n);  /* J D^-1 J' */
            lower[i * 3 + j] = dot(n, dJ + i * n, JMi + j * n);  /* dJ D^-1 J' */
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            dlam[i * 3 + j] = lower[i * 3 + j] + lower[j * 3 + i] -
                              dot(n, JMiS + i * n, JMi + j * n);
}

static void mat3_vec(const double *A, const double *x, double *y) {
    for (int i = 0; i < 3; i++)
        y[i] = A[i * 3] * x[0] + A[i * 3 + 1] * x[1] + A[i * 3 + 2] * x[2];
}

static PyObject *py_contact_row(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 14) {
        PyErr_SetString(PyExc_TypeError, "contact_row takes 14 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[5]);
    if (n < 0) return NULL;
    Arg held[10];
    memset(held, 0, sizeof held);
    double gamma = PyFloat_AsDouble(args[10]), limit = PyFloat_AsDouble(args[11]);
    double c = PyFloat_AsDouble(args[12]), zero_speed = PyFloat_AsDouble(args[13]);
    if (PyErr_Occurred() || get_vector(args[0], 3 * n, 0, 0, &held[0], "J") < 0 ||
        get_vector(args[1], 3 * n, 0, 0, &held[1], "dJ") < 0 ||
        get_vector(args[2], 3, 0, 0, &held[2], "p") < 0 ||
        get_vector(args[3], n * n, 0, 0, &held[3], "mass_inv") < 0 ||
        get_vector(args[4], n * n, 0, 0, &held[4], "coriolis") < 0 ||
        get_vector(args[5], n, 0, 0, &held[5], "dq") < 0 ||
        get_vector(args[6], n, 0, 0, &held[6], "drift") < 0 ||
        get_vector(args[7], 3, 0, 1, &held[7], "human_point") < 0 ||
        get_vector(args[8], n, 0, 1, &held[8], "uncertainty") < 0 ||
        get_vector(args[9], n, 1, 0, &held[9], "r") < 0) {
        release(held, 10);
        return NULL;
    }
    const int m = (int)n;
    const double *J = data(&held[0]), *dJ = data(&held[1]), *p = data(&held[2]);
    const double *dq = data(&held[5]), *drift = data(&held[6]);
    const double *human = data(&held[7]), *uncertainty = data(&held[8]);
    double *r = (double *)held[9].view.buf;
    double JMi[3 * MAX_JOINTS], lam[9], dlam[9], v[3], u[3], alpha[3], w[3];
    for (int i = 0; i < 3; i++) v[i] = dot(m, J + i * m, dq);
    double s, k, beta;
    int live = 0, motion = 1;
    double distance = 0.0;
    if (human) {
        double d[3] = {human[0] - p[0], human[1] - p[1], human[2] - p[2]};
        distance = sqrt(dot(3, d, d));
        if (!(distance < 1e-6)) {  /* at the person the direction is undefined: motion */
            motion = 0;
            for (int i = 0; i < 3; i++) u[i] = d[i] / distance;
        }
    }
    if (motion) {
        double speed = sqrt(dot(3, v, v));
        if (speed < zero_speed) goto done;
        for (int i = 0; i < 3; i++) u[i] = v[i] / speed;
        s = speed;
        contact_terms(m, J, dJ, data(&held[3]), data(&held[4]), JMi, lam, dlam);
        mat3_vec(lam, u, w);  /* Lambda^-1 u */
        double a = dot(3, u, w), uw = a;
        k = a + c;
        double q = s * s / (k * k);
        for (int i = 0; i < 3; i++) alpha[i] = (s / k) * u[i] - q * (w[i] - u[i] * uw) / speed;
        mat3_vec(dlam, u, w);
        beta = -0.5 * q * dot(3, u, w);
    } else {
        s = dot(3, u, v);
        if (s <= zero_speed) goto done;  /* receding (or still): nothing towards the person */
        double du[3];
        for (int i = 0; i < 3; i++) du[i] = -(v[i] - u[i] * s) / distance;
        contact_terms(m, J, dJ, data(&held[3]), data(&held[4]), JMi, lam, dlam);
        mat3_vec(lam, u, w);
        double a = dot(3, u, w);
        k = a + c;
        for (int i = 0; i < 3; i++) alpha[i] = (s / k) * u[i];
        mat3_vec(lam, du, w);
        double da = 2.0 * dot(3, u, w);
        mat3_vec(dlam, u, w);
        da += dot(3, u, w);
        beta = (s / k) * dot(3, du, v) - 0.5 * (s * s / (k * k)) * da;
    }
    live = 1;
    double energy = 0.5 * s * s / k;
    for (int j = 0; j < m; j++)  /* r = D^-1 J' alpha = JMi' alpha */
        r[j] = JMi[j] * alpha[0] + JMi[m + j] * alpha[1] + JMi[2 * m + j] * alpha[2];
    double forced = 0.0;  /* alpha' (J D^-1 drift + dJ dq) */
    for (int i = 0; i < 3; i++) forced += alpha[i] * (dot(m, JMi + i * m, drift) +
                                                      dot(m, dJ + i * m, dq));
    double b = gamma * (limit - energy) - forced - beta;
    if (uncertainty) {
        double margin = 0.0;
        for (int j = 0; j < m; j++) margin += fabs(r[j]) * uncertainty[j];
        b -= margin;
    }
    release(held, 10);
    return Py_BuildValue("(idd)", live, energy, b);
done:
    release(held, 10);
    return Py_BuildValue("(idd)", 0, 0.0, INFINITY);
}

/* rows_projection(R, b, u_nom, tolerance, singular, out) -> found: qp.project_onto_rows,
 * the least-norm change of u_nom that meets every row R u <= b (R (m, n) row-major, m of
 * 1-3), into out; 0 where no active set qualifies (out untouched). The same active sets in
 * the same order, Cramer's rule and checks on the Gram matrix as the Python, which works in
 * Python floats past R R' and R u_nom: those and the multipliers' product are plain loops
 * here, so its numbers within rounding (test_contact_energy). */
static int small_solve(int k, const double g[3][3], const double *rhs, double singular,
                       double *x) {  /* qp._solve_small: 0 where g is singular */
    if (k == 1) {
        if (!(g[0][0] > 0.0)) return 0;
        x[0] = rhs[0] / g[0][0];
        return 1;
    }
    if (k == 2) {
        double a = g[0][0], b = g[0][1], c = g[1][0], d = g[1][1];
        double det = a * d - b * c;
        if (det <= singular * a * d) return 0;
        x[0] = (d * rhs[0] - b * rhs[1]) / det;
        x[1] = (a * rhs[1] - c * rhs[0]) / det;
        return 1;
    }
    double a = g[0][0], b = g[0][1], c = g[0][2], d = g[1][0], e = g[1][1], f = g[1][2];
    double h = g[2][0], i = g[2][1], j = g[2][2];
    double co0 = e * j - f * i, co1 = f * h - d * j, co2 = d * i - e * h;
    double det = a * co0 + b * co1 + c * co2;
    if (det <= singular * a * e * j) return 0;
    double X = rhs[0], Y = rhs[1], Z = rhs[2];
    x[0] = (X * co0 + b * (f * Z - Y * j) + c * (Y * i - e * Z)) / det;
    x[1] = (a * (Y * j - f * Z) + X * co1 + c * (d * Z - Y * h)) / det;
    x[2] = (a * (e * Z - Y * i) + b * (Y * h - d * Z) + X * co2) / det;
    return 1;
}

static int subset_order(int m, int violated, int *sets) {
    /* qp._active_sets as bit masks (m <= 3: three bits): the subsets of `violated` (largest
     * first), then every other set of the m rows (smallest first); each size in
     * combinations' order, which ORDER lists: (0), (1), (2), (0 1), (0 2), (1 2), (0 1 2) */
    static const int ORDER[7] = {1, 2, 4, 3, 5, 6, 7}, SIZE[7] = {1, 1, 1, 2, 2, 2, 3};
    int count = 0, rows = 1 << m;
    for (int size = m; size >= 1; size--)
        for (int t = 0; t < 7; t++)
            if (SIZE[t] == size && ORDER[t] < rows && (ORDER[t] & ~violated) == 0)
                sets[count++] = ORDER[t];
    for (int t = 0; t < 7; t++)
        if (ORDER[t] < rows && (ORDER[t] & ~violated) != 0) sets[count++] = ORDER[t];
    return count;
}

/* qp.project_onto_rows of k rows R (k, dim) row-major, b (k,), into out: 1 found, 0 none */
static int rows_projection_into(int k, int dim, const double *R, const double *b,
                                const double *u_nom, double tolerance, double singular,
                                double *out) {
    double gram[3][3], excess[3], slack[3], lam[3], sub[3][3], rhs[3];
    int violated = 0, found = 0;
    for (int i = 0; i < k; i++) {
        for (int j = 0; j < k; j++) gram[i][j] = dot(dim, R + i * dim, R + j * dim);
        excess[i] = dot(dim, R + i * dim, u_nom) - b[i];
        slack[i] = tolerance * (1.0 + fabs(b[i]));
        if (excess[i] > 0.0) violated |= 1 << i;
    }
    if (!violated) {
        memcpy(out, u_nom, dim * sizeof(double));
        return 1;
    }
    int sets[7], count = subset_order(k, violated, sets);
    double multipliers[3] = {0.0, 0.0, 0.0};
    for (int t = 0; t < count && !found; t++) {
        int active[3], size = 0;
        for (int i = 0; i < k; i++)
            if (sets[t] & (1 << i)) active[size++] = i;
        for (int a = 0; a < size; a++) {
            rhs[a] = excess[active[a]];
            for (int c = 0; c < size; c++) sub[a][c] = gram[active[a]][active[c]];
        }
        if (!small_solve(size, (const double(*)[3])sub, rhs, singular, lam)) continue;
        int negative = 0;
        for (int a = 0; a < size; a++) negative |= lam[a] < 0.0;
        if (negative) continue;
        int others = 1;  /* qp._meets_the_others */
        for (int i = 0; i < k && others; i++) {
            if (sets[t] & (1 << i)) continue;
            double rest = excess[i];
            for (int a = 0; a < size; a++) rest -= gram[i][active[a]] * lam[a];
            if (rest > slack[i]) others = 0;
        }
        if (!others) continue;
        for (int a = 0; a < size; a++) multipliers[active[a]] = lam[a];
        found = 1;
    }
    if (found)
        for (int j = 0; j < dim; j++) {
            double change = 0.0;
            for (int i = 0; i < k; i++) change += multipliers[i] * R[i * dim + j];
            out[j] = u_nom[j] - change;
        }
    return found;
}

static PyObject *py_rows_projection(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 6) {
        PyErr_SetString(PyExc_TypeError, "rows_projection takes 6 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[2]);
    if (n < 0) return NULL;
    Arg held[4];
    memset(held, 0, sizeof held);
    double tolerance = PyFloat_AsDouble(args[3]), singular = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred() || get_vector(args[2], n, 0, 0, &held[2], "u_nom") < 0 ||
        get_vector(args[5], n, 1, 0, &held[3], "out") < 0) {
        release(held, 4);
        return NULL;
    }
    Py_ssize_t m = get_numbers(args[1], -1, 0, &held[1], "b");
    if (m >= 0 && (m < 1 || m > 3)) {
        PyErr_Format(PyExc_ValueError, "rows_projection takes 1-3 rows; got %zd", m);
        m = -1;
    }
    if (m < 0 || get_vector(args[0], m * n, 0, 0, &held[0], "R") < 0) {
        release(held, 4);
        return NULL;
    }
    int found = rows_projection_into((int)m, (int)n, data(&held[0]), data(&held[1]),
                                     data(&held[2]), tolerance, singular,
                                     (double *)held[3].view.buf);
    release(held, 4);
    return PyLong_FromLong(found);
}

/* closing_step(P1, b1, e1, d1, kappa1, bound1, P2, b2, e2, d2, kappa2, bound2, u, damping,
 * lower, upper, R, rb, tolerance, row_tolerance, curvature_floor, out) -> code:
 * stacking._closing_step of the condition max_i (c_i(u) - bound_i) over one or two pieces
 * (P2 ... None without a second; b2 None says so): u moved along -damping until it holds,
 * each step the root of the largest piece's quadratic along it, into out; code 1: out
 * meets the condition, the box and the rows R u <= rb + row_tolerance (R (k, n), rb (k,),
 * both None without rows) to their tolerances; 0: none found (the Python's None). The
 * values are conditions.py's to the bit (scaled_value, as py_value); the gradient and the
 * dot products are plain loops, so the answer is the Python's within rounding
 * (test_loops). */
static double pieces_value(const Condition *c, const double *bound, int pieces,
                           const double *u, int *largest) {
    double best = condition_value(&c[0], u) - bound[0];  /* Worst: the first of equal ones */
    *largest = 0;
    for (int i = 1; i < pieces; i++) {
        double v = condition_value(&c[i], u) - bound[i];
        if (v > best) {
            best = v;
            *largest = i;
        }
    }
    return best;
}

/* The closing step of stacking._closing_step into u (u0 moved): 1 found, 0 none. */
static int closing_step_into(const Condition *c, const double *bound, int pieces,
                             const double *u0, const double *d, const double *lower,
                             const double *upper, const double *R, const double *rb,
                             Py_ssize_t k, double tolerance, double row_tolerance,
                             double floor, double *u) {
    const int m = c[0].n;
    double g[MAX_JOINTS], shifted[MAX_JOINTS];
    if (u != u0) memcpy(u, u0, m * sizeof(double));
    int largest;
    double excess = pieces_value(c, bound, pieces, u, &largest);
    for (int step = 0; step < pieces + 1; step++) {
        if (excess <= tolerance) break;
        condition_gradient(&c[largest], u, g);
        double slope = dot(m, g, d);
        for (int i = 0; i < m; i++) shifted[i] = u[i] - d[i];
        int ignored;
        double curvature = pieces_value(c, bound, pieces, shifted, &ignored) - excess + slope;
        if (slope <= 0.0) return 0;
        double mu;
        if (curvature > floor * slope) {
            double disc = slope * slope - 4.0 * curvature * excess;
            if (disc < 0.0) return 0;
            mu = (slope - sqrt(disc)) / (2.0 * curvature);
        } else {
            mu = excess / slope;
        }
        for (int i = 0; i < m; i++) u[i] = u[i] - mu * d[i];
        excess = pieces_value(c, bound, pieces, u, &largest);
    }
    if (!(excess <= tolerance)) return 0;  /* NaN too, as the Python's > fails the check */
    for (int i = 0; i < m; i++)
        if (!(u[i] <= upper[i] + tolerance && u[i] >= lower[i] - tolerance)) return 0;
    for (Py_ssize_t r = 0; r < k; r++)
        if (!(dot(m, R + r * m, u) <= rb[r] + row_tolerance)) return 0;
    return 1;
}

static PyObject *py_closing_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 22) {
        PyErr_SetString(PyExc_TypeError, "closing_step takes 22 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[12]);
    if (n < 0) return NULL;
    Arg held[12];
    memset(held, 0, sizeof held);
    Condition c[2];
    double bound[2];
    int pieces = args[7] == Py_None ? 1 : 2, found = 0;
    for (int i = 0; i < pieces; i++) {
        if (condition_of(args + 6 * i, n, held + 3 * i, &c[i]) < 0) goto fail;
        bound[i] = PyFloat_AsDouble(args[6 * i + 5]);
    }
    double tolerance = PyFloat_AsDouble(args[18]), row_tolerance = PyFloat_AsDouble(args[19]);
    double floor = PyFloat_AsDouble(args[20]);
    if (PyErr_Occurred() || get_vector(args[12], n, 0, 0, &held[6], "u") < 0 ||
        get_vector(args[13], n, 0, 0, &held[7], "damping") < 0 ||
        get_vector(args[14], n, 0, 0, &held[8], "lower") < 0 ||
        get_vector(args[15], n, 0, 0, &held[9], "upper") < 0 ||
        get_vector(args[21], n, 1, 0, &held[10], "out") < 0)
        goto fail;
    Py_ssize_t k = 0;
    if (args[17] != Py_None && (k = get_numbers(args[17], -1, 0, &held[11], "rb")) < 0)
        goto fail;
    Arg rows;
    memset(&rows, 0, sizeof rows);
    if (k > 0 && get_vector(args[16], k * n, 0, 0, &rows, "R") < 0) goto fail;
    found = closing_step_into(c, bound, pieces, data(&held[6]), data(&held[7]),
                              data(&held[8]), data(&held[9]), data(&rows), data(&held[11]),
                              k, tolerance, row_tolerance, floor,
                              (double *)held[10].view.buf);
    if (rows.held) PyBuffer_Release(&rows.view);
    release(held, 12);
    return PyLong_FromLong(found);
fail:
    release(held, 12);
    return NULL;
}

#define PLANE_NONE 0
#define PLANE_ACTIVE 1
#define PLANE_FAILED 2
#define PLANE_OTHER -1

/* rate_closed_form(A, c, offset, hold, shift, dq, ramp, period, gamma, reserve_now, u_nom,
 * lower, upper, quadric_tolerance, quadric_steps, tolerance, out) -> code:
 * rate_limit._rate_closed_form, G_rate's minimiser where its power is positive: P, b, e of
 * RateTerms.quadratic (A.dot(shift) and u_nom.dot(P) by numpy's own matrix product, its
 * dots numpy's), g0 at u_nom, the projection onto the quadric (the compiled search), and
 * the Python's checks (met, power positive, in the box within tolerance, G_rate at it
 * within tolerance). 1: out holds it; 0: none (the Python's None); -1: a number not
 * finite, or a factor that fails: out untouched, the caller runs the Python (its
 * eigendecomposition then decides). The same operations, so the Python's bits
 * (test_default_step) */
static PyObject *py_rate_closed_form(PyObject *self, PyObject *const *args,
                                     Py_ssize_t nargs) {
    if (nargs != 17) {
        PyErr_SetString(PyExc_TypeError, "rate_closed_form takes 17 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[1]);
    if (n < 0) return NULL;
    Arg held[8];
    memset(held, 0, sizeof held);
    PyArrayObject *P_of = NULL;
    PyObject *As = NULL, *uP = NULL;
    int code = -1;
    double offset = PyFloat_AsDouble(args[2]), hold = PyFloat_AsDouble(args[3]);
    double ramp = PyFloat_AsDouble(args[6]), period = PyFloat_AsDouble(args[7]);
    double gamma = PyFloat_AsDouble(args[8]), reserve_now = PyFloat_AsDouble(args[9]);
    double share = PyFloat_AsDouble(args[13]), tolerance = PyFloat_AsDouble(args[15]);
    long steps = PyLong_AsLong(args[14]);
    if (PyErr_Occurred() || get_vector(args[0], n * n, 0, 0, &held[0], "A") < 0 ||
        get_vector(args[1], n, 0, 0, &held[1], "c") < 0 ||
        get_vector(args[4], n, 0, 0, &held[2], "shift") < 0 ||
        get_vector(args[5], n, 0, 0, &held[3], "dq") < 0 ||
        get_vector(args[10], n, 0, 0, &held[4], "u_nom") < 0 ||
        get_vector(args[11], n, 0, 0, &held[5], "lower") < 0 ||
        get_vector(args[12], n, 0, 0, &held[6], "upper") < 0 ||
        get_vector(args[16], n, 1, 0, &held[7], "out") < 0)
        goto fail;
    const int m = (int)n;
    const double *A = data(&held[0]), *c = data(&held[1]), *shift = data(&held[2]);
    const double *dq = data(&held[3]), *u_nom = data(&held[4]), *lower = data(&held[5]);
    const double *upper = data(&held[6]);
    double *out = (double *)held[7].view.buf;
    int finite = isfinite(offset) && isfinite(hold) && isfinite(ramp) && isfinite(period) &&
                 isfinite(gamma) && isfinite(reserve_now) && all_finite(m * m, A);
    for (int i = 1; i < 7 && finite; i++) finite = all_finite(m, data(&held[i]));
    if (!finite) goto done;
    npy_intp shape[2] = {n, n};
    P_of = (PyArrayObject *)PyArray_SimpleNew(2, shape, NPY_DOUBLE);
    if (!P_of) goto fail;
    double *P = (double *)PyArray_DATA(P_of), b[MAX_JOINTS], v[MAX_JOINTS], w[MAX_JOINTS];
    double scale = ramp * period;
    for (int i = 0; i < m; i++)  /* hold A + dq dq' / (ramp period), elementwise */
        for (int j = 0; j < m; j++) P[i * m + j] = hold * A[i * m + j] + dq[i] * dq[j] / scale;
    As = PyArray_MatrixProduct2(args[0], args[4], NULL);  /* A.dot(shift) */
    if (!As) goto fail;
    const double *as = (const double *)PyArray_DATA((PyArrayObject *)As);
    for (int i = 0; i < m; i++) b[i] = hold * as[i] + c[i];
    Condition G = {m, A, c, NULL, -offset, 0.0};  /* HoldTerms.__call__ */
    double e = scaled_value(&G, hold, shift) + (gamma * reserve_now - reserve_now / period);
    uP = PyArray_MatrixProduct2(args[10], (PyObject *)P_of, NULL);  /* u_nom.dot(P) */
    if (!uP) goto fail;
    double g0 = 0.5 * numpy_dot_of((const double *)PyArray_DATA((PyArrayObject *)uP), u_nom,
                                   n) + numpy_dot_of(b, u_nom, n) + e;
    /* what the compiled search's own entry point refuses: the Python decides */
    if (!isfinite(g0) || !isfinite(e) || !all_finite(m * m, P) || !all_finite(m, b)) goto done;
    if (g0 <= 0.0) {
        code = 0;
        goto done;
    }
    int met = project_onto_quadric(m, u_nom, P, b, -e, g0, share, (int)steps, v);
    if (met != 0 && met != 1) goto done;  /* not definite: the eigendecomposition decides */
    code = 0;
    if (!met || numpy_dot_of(dq, v, n) <= 0.0) goto done;  /* a NaN passes, as there */
    for (int i = 0; i < m; i++)
        if (!(v[i] <= upper[i] + tolerance && v[i] >= lower[i] - tolerance)) goto done;
    for (int i = 0; i < m; i++) w[i] = v[i] + shift[i];
    double power = numpy_dot_of(dq, v, n);  /* RateTerms.value: the reserve's max(0, p) */
    power = power > 0.0 ? power : 0.0;
    double value = scaled_value(&G, hold, w) + gamma * reserve_now +
                   (power * power / (2.0 * ramp) - reserve_now) / period;
    if (value > tolerance) goto done;
    memcpy(out, v, n * sizeof(double));
    code = 1;
done:
    Py_XDECREF(P_of);
    Py_XDECREF(As);
    Py_XDECREF(uP);
    release(held, 8);
    return PyLong_FromLong(code);
fail:
    Py_XDECREF(P_of);
    Py_XDECREF(As);
    Py_XDECREF(uP);
    release(held, 8);
    return NULL;
}

/* plane_step(P1, b1, e1, d1, kappa1, bound1, P2, b2, e2, d2, kappa2, bound2, R, rb, u_nom,
 * start, lower, upper, damping, row_slack, singular, tolerance, row_tolerance,
 * curvature_floor, out) -> code: stacking.solve_on_tangent_planes of the condition
 * max_i (c_i(u) - bound_i) over one or two pieces (P2 ... None without a second; b2 None
 * says so) and the contact rows R u <= rb (R (k, n), rb (k,), inf for a void row; both
 * None without rows): each piece's tangent plane at start clipped into the box (the
 * gradient's P u by numpy's own matrix product, its dots numpy's), the projection onto
 * the planes and the live rows (qp.project: the rows' closed form where it lies in the
 * box; one live row alone, its boxed least change as boxed.least_change makes it), then
 * the closing step along -damping, into out. PLANE_ACTIVE: out holds the answer;
 * PLANE_FAILED: the closing step found none; PLANE_NONE: no box torque meets the one
 * plane (or the answer was not finite); PLANE_OTHER: out untouched, the caller runs the
 * Python (a term or an input not finite, or a problem for OSQP: the box binding with
 * several live rows, more than three). The same calls, each as the Python makes it, so
 * its bits (test_default_step) */
static PyObject *py_plane_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 25) {
        PyErr_SetString(PyExc_TypeError, "plane_step takes 25 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[14]);
    if (n < 0) return NULL;
    Arg held[14];
    memset(held, 0, sizeof held);
    Condition c[2];
    double bound[2];
    PyArrayObject *point_of = NULL, *gradient_of[2] = {NULL, NULL};
    int pieces = args[7] == Py_None ? 1 : 2, finite = 0, code = PLANE_OTHER;
    for (int i = 0; i < pieces; i++) {
        int rc = condition_of(args + 6 * i, n, held + 3 * i, &c[i]);
        if (rc < 0) goto fail;
        finite |= rc;
        bound[i] = PyFloat_AsDouble(args[6 * i + 5]);
    }
    double row_slack = PyFloat_AsDouble(args[19]), singular = PyFloat_AsDouble(args[20]);
    double tolerance = PyFloat_AsDouble(args[21]), row_tolerance = PyFloat_AsDouble(args[22]);
    double floor = PyFloat_AsDouble(args[23]);
    if (PyErr_Occurred() || get_vector(args[14], n, 0, 0, &held[6], "u_nom") < 0 ||
        get_vector(args[15], n, 0, 0, &held[7], "start") < 0 ||
        get_vector(args[16], n, 0, 0, &held[8], "lower") < 0 ||
        get_vector(args[17], n, 0, 0, &held[9], "upper") < 0 ||
        get_vector(args[18], n, 0, 0, &held[10], "damping") < 0 ||
        get_vector(args[24], n, 1, 0, &held[11], "out") < 0)
        goto fail;
    Py_ssize_t k = 0;
    if (args[13] != Py_None && (k = get_numbers(args[13], -1, 0, &held[12], "rb")) < 0)
        goto fail;
    if (k > 0 && get_vector(args[12], k * n, 0, 0, &held[13], "R") < 0) goto fail;
    const int m = (int)n;
    const double *u_nom = data(&held[6]), *start = data(&held[7]), *lower = data(&held[8]);
    const double *upper = data(&held[9]), *damping = data(&held[10]);
    const double *R = data(&held[13]), *rb = data(&held[12]);
    double *out = (double *)held[11].view.buf;
    if (finite != 0 || k > 3 || !isfinite(bound[0]) || (pieces == 2 && !isfinite(bound[1])) ||
        !all_finite(m, u_nom) || !all_finite(m, start) || !all_finite(m, lower) ||
        !all_finite(m, upper) || !all_finite(m, damping) || (k && !all_finite((int)k * m, R)))
        goto done;
    point_of = new_vector(n);
    if (!point_of) goto fail;
    double *point = (double *)PyArray_DATA(point_of);
    numpy_clip(n, start, lower, upper, point);  /* qp.clip(start, lower, upper) */
    /* the planes (stacking._tangent_planes) and the live rows, in the Projection's order */
    double live_R[3 * MAX_JOINTS], live_b[3], *g[2] = {NULL, NULL};
    int live = 0;
    for (int p = 0; p < pieces; p++) {
        gradient_of[p] = new_vector(n);
        if (!gradient_of[p]) goto fail;
        g[p] = (double *)PyArray_DATA(gradient_of[p]);
        if (c[p].P) {  /* Condition.gradient: P.dot(u) + b, then the reserve's */
            PyObject *Pu = PyArray_MatrixProduct2(args[6 * p], (PyObject *)point_of, NULL);
            if (!Pu) goto fail;
            const double *pu = (const double *)PyArray_DATA((PyArrayObject *)Pu);
            for (int i = 0; i < m; i++) g[p][i] = pu[i] + c[p].b[i];
            Py_DECREF(Pu);
        } else {
            memcpy(g[p], c[p].b, n * sizeof(double));
        }
        if (c[p].kappa > 0.0) {
            double power = numpy_dot_of(c[p].d, point, n);
            if (power > 0.0) {
                double scale = c[p].kappa * power;
                for (int i = 0; i < m; i++) g[p][i] = g[p][i] + scale * c[p].d[i];
            }
        }
        /* Bounded.value: the condition's value less its bound */
        double rhs = numpy_dot_of(g[p], point, n) - (condition_value(&c[p], point) - bound[p]);
        if (!isfinite(rhs) || !all_finite(m, g[p])) goto done;
        memcpy(live_R + live * m, g[p], n * sizeof(double));
        live_b[live++] = rhs;
    }
    for (Py_ssize_t r = 0; r < k; r++) {
        if (rb[r] == INFINITY) continue;  /* a void row (qp.project's live rows) */
        if (!isfinite(rb[r])) goto done;
        if (live == 3) goto done;  /* four or more: OSQP's */
        memcpy(live_R + live * m, R + r * m, n * sizeof(double));
        live_b[live++] = rb[r];
    }
    double x[MAX_JOINTS], clipped[MAX_JOINTS], braking[MAX_JOINTS];
    if (!(rows_projection_into(live, m, live_R, live_b, u_nom, row_slack, singular, x) &&
          in_box(x, lower, upper, n))) {
        if (live != 1) goto done;  /* the box binds several rows: OSQP's */
        /* qp._one_row_in_box: boxed.least_change of conditions.linear(g, rhs) */
        Condition row = {m, NULL, g[0], NULL, -live_b[0], 0.0};
        numpy_clip(n, u_nom, lower, upper, clipped);
        if (condition_value(&row, clipped) <= 0.0) {
            int same = 1;
            for (int i = 0; i < m; i++) same &= clipped[i] == u_nom[i];
            memcpy(x, same ? u_nom : clipped, n * sizeof(double));
        } else {
            linear_braking_into(n, g[0], lower, upper, braking);  /* boxed._linear_braking */
            if (condition_value(&row, braking) > 0.0) {
                code = PLANE_NONE;
                goto done;
            }
            if (linear_least_change_into((PyObject *)gradient_of[0], g[0], -live_b[0], u_nom,
                                         lower, upper, n, x) < 0)
                goto fail;
        }
        if (!all_finite(m, x)) {
            code = PLANE_NONE;
            goto done;
        }
    }
    /* stacking._closing_step of the pieces, every row (a void one's inf never binds) */
    code = closing_step_into(c, bound, pieces, x, damping, lower, upper, R, rb, k, tolerance,
                             row_tolerance, floor, out)
               ? PLANE_ACTIVE : PLANE_FAILED;
done:
    Py_XDECREF(point_of);
    Py_XDECREF(gradient_of[0]);
    Py_XDECREF(gradient_of[1]);
    release(held, 14);
    return PyLong_FromLong(code);
fail:
    Py_XDECREF(point_of);
    Py_XDECREF(gradient_of[0]);
    Py_XDECREF(gradient_of[1]);
    release(held, 14);
    return NULL;
}

/* numpy's sum of |x_i| (np.abs(x).sum(): its pairwise sum, 8 accumulators from n = 8 on,
 * test_loops), so numpy's bits */
static double numpy_abs_sum(const double *x, int n) {
    if (n < 8) {
        double s = -0.0;
        for (int i = 0; i < n; i++) s += fabs(x[i]);
        return s;
    }
    double r[8];
    int i = 0;
    for (int j = 0; j < 8; j++) r[j] = fabs(x[j]);
    for (i = 8; i < n - (n % 8); i += 8)
        for (int j = 0; j < 8; j++) r[j] += fabs(x[i + j]);
    double s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
    for (; i < n; i++) s += fabs(x[i]);
    return s;
}

/* The condition at u clipped into [lower, upper] (Condition.value_in). */
static double value_in(const Condition *c, const double *u, const double *lower,
                       const double *upper) {
    double clipped[MAX_JOINTS];
    numpy_clip(c->n, u, lower, upper, clipped);
    return condition_value(c, clipped);
}

#define HOLD_RATE_INACTIVE 0
#define HOLD_RATE_ACTIVE 1
#define HOLD_RATE_SATURATED 2
#define HOLD_RATE_OTHER -1

typedef struct {  /* hold_rate_step's numbers, as the Python's names them */
    double g0, condition, hold_energy, safety_power, gate_value;
} HoldRate;

/* The hold condition's answer (solve_sampled) kept where the rate-limit condition meets
 * it (solve_rate_limited's first return), the safety power (EnergyFilter._solve_sampled)
 * and the output gate's check (gate.gate) of what is returned; u (in: the nominal, out:
 * the command). The arguments: hold_rate_step's, below. */
static int hold_rate(int n, const double *A, double hold, const double *c, double offset,
                     double *u, const double *dq, const double *applied, double ramp_scale,
                     double period, double gamma, double zero_velocity,
                     const double *const box[4], double share, int steps,
                     double constraint_tolerance, double gate_tolerance, HoldRate *out) {
    const double *rate_lower = box[0], *rate_upper = box[1];
    const double *torque_lower = box[2], *torque_upper = box[3];
    double u_nom[MAX_JOINTS] = {0.0}, w_nom[MAX_JOINTS] = {0.0}, w[MAX_JOINTS];
    double P[MAX_JOINTS * MAX_JOINTS];
    if (!(n <= MAX_JOINTS && isfinite(hold) && hold > 0.0 && isfinite(offset) &&
          all_finite(n * n, A) && all_finite(n, c) && all_finite(n, u) && all_finite(n, dq) &&
          (!applied || all_finite(n, applied))))
        return HOLD_RATE_OTHER;
    memcpy(u_nom, u, n * sizeof(double));
    for (int i = 0; i < n; i++) w_nom[i] = u_nom[i] + 0.0;  /* u_nom + the zero shift */
    double hold_nominal = 0.5 * hold * quadratic(n, A, w_nom);
    double g0 = hold_nominal + dot(n, c, w_nom) - offset;
    int code = HOLD_RATE_INACTIVE;
    out->g0 = out->condition = g0;
    out->hold_energy = hold_nominal;
    for (int a = 0; a < n * n; a++) P[a] = hold * A[a];
    if (g0 > 0.0) {
        if (project_onto_quadric(n, w_nom, P, c, offset, g0, share, steps, w) != 1)
            return HOLD_RATE_OTHER;  /* infeasible, or not definite: the Python's */
        out->hold_energy = 0.5 * hold * quadratic(n, A, w);
        out->condition = out->hold_energy + dot(n, c, w) - offset;
        for (int i = 0; i < n; i++) u[i] = w[i] - 0.0;
        code = HOLD_RATE_ACTIVE;
    }
    /* G_rate (rate_limit.rate_condition): the ramp, the reserve of the torque applied now */
    double speed = numpy_abs_sum(dq, n);
    double ramp = ramp_scale * (zero_velocity > speed ? zero_velocity : speed);
    double reserve_now = 0.0;
    if (applied) {
        double power = numpy_dot_of(dq, applied, n);
        power = power > 0.0 ? power : 0.0;
        reserve_now = power * power / (2.0 * ramp);
    }
    Condition plain = {n, P, c, NULL, -offset, 0.0};
    Condition rate = {n, P, c, dq, -offset + (gamma * reserve_now - reserve_now / period),
                      1.0 / (ramp * period)};
    if (!(value_in(&rate, u, rate_lower, rate_upper) <= constraint_tolerance))
        return HOLD_RATE_OTHER;  /* the rate-limit condition's own solve */
    if (!in_box(u, torque_lower, torque_upper, n)) {  /* the robot clips it anyway */
        numpy_clip(n, u, torque_lower, torque_upper, u);
        code = code == HOLD_RATE_INACTIVE ? HOLD_RATE_SATURATED : code;
    }
    out->safety_power = 0.0;
    if (code == HOLD_RATE_ACTIVE) {  /* between the clips into the rate box */
        double at_u = in_box(u, rate_lower, rate_upper, n) ? out->condition :
                      value_in(&plain, u, rate_lower, rate_upper);
        double at_nominal = in_box(u_nom, rate_lower, rate_upper, n) ? g0 :
                            value_in(&plain, u_nom, rate_lower, rate_upper);
        out->safety_power = at_u - at_nominal;
    }
    /* the gate: finite, boxed, G_rate held at what the robot applies of it */
    if (!(all_finite(n, u) && in_box(u, torque_lower, torque_upper, n)))
        return HOLD_RATE_OTHER;
    out->gate_value = value_in(&rate, u, rate_lower, rate_upper);
    return out->gate_value <= gate_tolerance ? code : HOLD_RATE_OTHER;
}

/* hold_rate_step(A, hold, coriolis, gamma, k_max, energy, dq, applied, ramp_scale, period,
 * zero_velocity, rate_lower, rate_upper, torque_lower, torque_upper, share, steps,
 * constraint_tolerance, gate_tolerance, u) -> (code, g0, condition, hold_energy,
 * safety_power, gate_value): the node's default step after its model terms, where gravity
 * is the robot's, there is no delay and no external torque (the shift w - u is zero). The
 * hold condition G(w) = hold/2 w'Aw + c'w - offset (sampled.condition: A = D^-1,
 * c = dq - hold/2 A C dq, A C dq numpy's own product, offset = gamma (k_max - energy)) at
 * the nominal u [Nm], projected where it is violated; kept where the rate-limit condition
 * (reserve kappa = 1 / (ramp period), ramp = ramp_scale max(||dq||_1, zero_velocity), the
 * reserve of ``applied``, None: zero) holds at its clip into the rate box to
 * constraint_tolerance; clipped into the torque box; checked as the gate checks it. u
 * holds the command on return. code HOLD_RATE_INACTIVE, _ACTIVE or _SATURATED; anything
 * else is HOLD_RATE_OTHER, u then undefined: the caller runs the Python, which answers
 * every case. The same operations as the Python's, in its order (numpy's dot where it
 * takes one), so its bits (test_default_step). */
static PyObject *py_hold_rate_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 20) {
        PyErr_SetString(PyExc_TypeError, "hold_rate_step takes 20 arguments");
        return NULL;
    }
    Py_ssize_t n = joints_of(args[6]);
    if (n < 0) return NULL;
    Arg held[9];
    memset(held, 0, sizeof held);
    double hold = PyFloat_AsDouble(args[1]), gamma = PyFloat_AsDouble(args[3]);
    double k_max = PyFloat_AsDouble(args[4]), energy = PyFloat_AsDouble(args[5]);
    double ramp_scale = PyFloat_AsDouble(args[8]), period = PyFloat_AsDouble(args[9]);
    double zero_velocity = PyFloat_AsDouble(args[10]), share = PyFloat_AsDouble(args[15]);
    long steps = PyLong_AsLong(args[16]);
    double constraint_tolerance = PyFloat_AsDouble(args[17]);
    double gate_tolerance = PyFloat_AsDouble(args[18]);
    if (PyErr_Occurred() || get_vector(args[0], n * n, 0, 0, &held[0], "A") < 0 ||
        get_vector(args[2], n, 0, 0, &held[1], "coriolis") < 0 ||
        get_vector(args[6], n, 0, 0, &held[2], "dq") < 0 ||
        get_vector(args[7], n, 0, 1, &held[3], "applied") < 0 ||
        get_vector(args[11], n, 0, 0, &held[4], "rate_lower") < 0 ||
        get_vector(args[12], n, 0, 0, &held[5], "rate_upper") < 0 ||
        get_vector(args[13], n, 0, 0, &held[6], "torque_lower") < 0 ||
        get_vector(args[14], n, 0, 0, &held[7], "torque_upper") < 0 ||
        get_vector(args[19], n, 1, 0, &held[8], "u") < 0) {
        release(held, 9);
        return NULL;
    }
    HoldRate out = {NAN, NAN, NAN, NAN, NAN};
    if (!(all_finite((int)(n * n), data(&held[0])) && all_finite((int)n, data(&held[1])))) {
        release(held, 9);  /* the Python's: sampled_state refuses such terms */
        return Py_BuildValue("(iddddd)", HOLD_RATE_OTHER, out.g0, out.condition,
                             out.hold_energy, out.safety_power, out.gate_value);
    }
    /* ndarray.dot's own product (its BLAS gemv): sampled.condition's bits */
    PyObject *product = PyArray_MatrixProduct2(args[0], args[2], NULL);
    if (!product || PyArray_NDIM((PyArrayObject *)product) != 1 ||
        PyArray_SIZE((PyArrayObject *)product) != n) {
        Py_XDECREF(product);
        release(held, 9);
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "A must be n x n");
        return NULL;
    }
    const double *Ac = (const double *)PyArray_DATA((PyArrayObject *)product);
    const double *dq = data(&held[2]);
    double c[MAX_JOINTS], half_hold = 0.5 * hold;
    for (Py_ssize_t i = 0; i < n; i++) c[i] = dq[i] - half_hold * Ac[i];
    Py_DECREF(product);
    const double *box[4] = {data(&held[4]), data(&held[5]), data(&held[6]), data(&held[7])};
    int code = hold_rate((int)n, data(&held[0]), hold, c, gamma * (k_max - energy),
                         (double *)held[8].view.buf, dq, data(&held[3]), ramp_scale, period,
                         gamma, zero_velocity, box, share, (int)steps, constraint_tolerance,
                         gate_tolerance, &out);
    release(held, 9);
    return Py_BuildValue("(iddddd)", code, out.g0, out.condition, out.hold_energy,
                         out.safety_power, out.gate_value);
}

static PyMethodDef methods[] = {
    {"f64", (PyCFunction)py_f64, METH_O, "compiled.f64, compiled (see the module's source)"},
    {"paper_closed_form", (PyCFunction)(void (*)(void))py_paper_closed_form, METH_FASTCALL,
     "continuous.solve_with_condition's inactive and closed-form answers, compiled"},
    {"linear_braking", (PyCFunction)(void (*)(void))py_linear_braking, METH_FASTCALL,
     "boxed._linear_braking, compiled"},
    {"rate_box", (PyCFunction)(void (*)(void))py_rate_box, METH_FASTCALL,
     "rate_limit.AppliedTorque.box's bounds, compiled"},
    {"linear_least_change", (PyCFunction)(void (*)(void))py_linear_least_change, METH_FASTCALL,
     "boxed._linear_least_change, compiled (see the module's source)"},
    {"clip", (PyCFunction)(void (*)(void))py_clip, METH_FASTCALL,
     "qp.clip of n joints into a new array, compiled"},
    {"contact_row", (PyCFunction)(void (*)(void))py_contact_row, METH_FASTCALL,
     "contact_energy.contact_row's row, compiled"},
    {"rows_projection", (PyCFunction)(void (*)(void))py_rows_projection, METH_FASTCALL,
     "qp.project_onto_rows, compiled"},
    {"rate_closed_form", (PyCFunction)(void (*)(void))py_rate_closed_form, METH_FASTCALL,
     "rate_limit._rate_closed_form, compiled (see the source)"},
    {"plane_step", (PyCFunction)(void (*)(void))py_plane_step, METH_FASTCALL,
     "stacking.solve_on_tangent_planes of one condition without rows (see the source)"},
    {"closing_step", (PyCFunction)(void (*)(void))py_closing_step, METH_FASTCALL,
     "stacking._closing_step, compiled"},
    {"max_abs", (PyCFunction)py_max_abs, METH_O, "the largest |x_i| (see the module's source)"},
    {"velocity_limited", (PyCFunction)(void (*)(void))py_velocity_limited, METH_FASTCALL,
     "rate_limit.VelocityRateLimiter.limited's step, compiled"},
    {"convex_least_change", (PyCFunction)(void (*)(void))py_convex_least_change,
     METH_FASTCALL, "boxed._convex_least_change, compiled (see the module's source)"},
    {"most_braking", (PyCFunction)(void (*)(void))py_most_braking, METH_FASTCALL,
     "boxed.minimize_on_box of a condition alone, compiled"},
    {"finite", (PyCFunction)py_finite, METH_O, "every number finite"},
    {"symmetric", (PyCFunction)(void (*)(void))py_symmetric, METH_FASTCALL,
     "the symmetric matrix of an upper triangle, into out"},
    {"inside", (PyCFunction)(void (*)(void))py_inside, METH_FASTCALL,
     "every joint inside the box, within the slack"},
    {"value", (PyCFunction)(void (*)(void))py_value, METH_FASTCALL,
     "a condition's value (see the module's source)"},
    {"hold_projection", (PyCFunction)(void (*)(void))py_hold_projection, METH_FASTCALL,
     "the hold condition at the nominal, and its projection (see the module's source)"},
    {"hold_rate_step", (PyCFunction)(void (*)(void))py_hold_rate_step, METH_FASTCALL,
     "the node's default step after its model terms, where it is common (see the source)"},
    {"project_onto_quadric", (PyCFunction)(void (*)(void))py_project_onto_quadric,
     METH_FASTCALL, "qp.project_onto_quadric, compiled (see the module's source)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_loops",
                                    "the solvers' inner loops, compiled", -1, methods};

PyMODINIT_FUNC PyInit__loops(void) {
    import_array();
    PyArray_Descr *float64 = PyArray_DescrFromType(NPY_DOUBLE);
    if (!float64) return NULL;
    numpy_dot = PyDataType_GetArrFuncs(float64)->dotfunc;
    Py_DECREF(float64);
    PyObject *numpy = PyImport_ImportModule("numpy");
    if (!numpy) return NULL;
    ndarray_type = PyObject_GetAttrString(numpy, "ndarray");
    numpy_require = PyObject_GetAttrString(numpy, "require");
    float64_type = PyObject_GetAttrString(numpy, "float64");
    requirements = PyUnicode_FromString("CA");
    Py_DECREF(numpy);
    if (!ndarray_type || !numpy_require || !float64_type || !requirements) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (!m) return NULL;
    PyModule_AddIntConstant(m, "MAX_JOINTS", MAX_JOINTS);
    PyModule_AddIntConstant(m, "OK", KERNEL_OK);
    PyModule_AddIntConstant(m, "BRAKING", KERNEL_BRAKING);
    PyModule_AddIntConstant(m, "SINGULAR", KERNEL_SINGULAR);
    PyModule_AddIntConstant(m, "NOT_FINITE", KERNEL_NOT_FINITE);
    PyModule_AddIntConstant(m, "NOT_DEFINITE", KERNEL_NOT_DEFINITE);
    PyModule_AddIntConstant(m, "PAPER_INACTIVE", PAPER_INACTIVE);
    PyModule_AddIntConstant(m, "PAPER_ACTIVE", PAPER_ACTIVE);
    PyModule_AddIntConstant(m, "PAPER_OTHER", PAPER_OTHER);
    PyModule_AddIntConstant(m, "HOLD_RATE_INACTIVE", HOLD_RATE_INACTIVE);
    PyModule_AddIntConstant(m, "HOLD_RATE_ACTIVE", HOLD_RATE_ACTIVE);
    PyModule_AddIntConstant(m, "HOLD_RATE_SATURATED", HOLD_RATE_SATURATED);
    PyModule_AddIntConstant(m, "HOLD_RATE_OTHER", HOLD_RATE_OTHER);
    PyModule_AddIntConstant(m, "PLANE_NONE", PLANE_NONE);
    PyModule_AddIntConstant(m, "PLANE_ACTIVE", PLANE_ACTIVE);
    PyModule_AddIntConstant(m, "PLANE_FAILED", PLANE_FAILED);
    PyModule_AddIntConstant(m, "PLANE_OTHER", PLANE_OTHER);
    return m;
}
