/* The rod solver's multiple-shooting Newton iteration (backend_sim/rod.py `_newton_numpy`), compiled.

The same discrete problem, step for step: one RK4 step per interval with its finite-difference Jacobian
(the frame turned about its own axes, the moment changed), the kinks and the tip moment as residuals,
the Newton step condensed to the tip's 3x3 system, the frames corrected by rotations, the step limited
to the largest turn and halved until the squared residual drops. rod.py builds the grid (nodes, compliances,
the internal force at the RK4 stages) and the start; this file only iterates. Arrays are float64,
C-contiguous, frames row-major. No Python objects are touched inside the loop, so it runs without the GIL.
*/
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "_buffers.h"

#define W 12 /* an interval's integrated state: R (9, row-major), m (3) */

typedef struct {
    int M;
    const double *h, *comp, *off, *nst, *tip_moment; /* M; M x 2 x 3; M x 2 x 3; 3 x M x 3; 3 */
    double eps[6], w[6], ms;
    double twists[3][9]; /* exp(eps e_j^) */
    double max_turn, far; /* rad: a node's largest turn in a step; a residual one step cannot finish from */
    int stall_steps;      /* shortened steps in a row before giving up (rod.py then applies the loads in increments) */
} Rod;

typedef struct {
    double *ahead, *dp, *G, *defect; /* M x 12, M x 3, M x 36, M x 6 */
    double err, merit;
} Shot;

static void hat(const double *w, double *W_) {
    W_[0] = 0; W_[1] = -w[2]; W_[2] = w[1];
    W_[3] = w[2]; W_[4] = 0; W_[5] = -w[0];
    W_[6] = -w[1]; W_[7] = w[0]; W_[8] = 0;
}

static void matmul3(const double *A, const double *B, double *C) { /* C = A B */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            C[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
}

static void matTmul3(const double *A, const double *B, double *C) { /* C = A^T B */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            C[3 * i + j] = A[i] * B[j] + A[3 + i] * B[3 + j] + A[6 + i] * B[6 + j];
}

static void rotation(const double *w, double *R) { /* exp(w^), Rodrigues */
    double a = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]), s1, s2, Wm[9], W2[9];
    if (a < 1e-8) {
        s1 = 1 - a * a / 6;
        s2 = 0.5 - a * a / 24;
    } else {
        double half = sin(0.5 * a) / (0.5 * a);
        s1 = sin(a) / a;
        s2 = 0.5 * half * half;
    }
    hat(w, Wm);
    matmul3(Wm, Wm, W2);
    for (int i = 0; i < 9; i++) R[i] = s1 * Wm[i] + s2 * W2[i];
    R[0] += 1; R[4] += 1; R[8] += 1;
}

static void vee_skew(const double *A, double *w) {
    w[0] = 0.5 * (A[7] - A[5]);
    w[1] = 0.5 * (A[2] - A[6]);
    w[2] = 0.5 * (A[3] - A[1]);
}

static void vee_log(const double *A, double *w) { /* rotation vector of a rotation under 90 deg */
    vee_skew(A, w);
    double s = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    if (s > 1e-12) {
        double k = asin(s < 1.0 ? s : 1.0) / s;
        w[0] *= k; w[1] *= k; w[2] *= k;
    }
}

static void right_jacobian_inv(const double *w, double *J) {
    double th = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]), t = th > 1e-8 ? th : 1e-8, c, Wm[9], W2[9];
    c = th < 1e-4 ? 1.0 / 12 + th * th / 720 : 1 / (t * t) - (1 + cos(t)) / (2 * t * sin(t));
    hat(w, Wm);
    matmul3(Wm, Wm, W2);
    for (int i = 0; i < 9; i++) J[i] = 0.5 * Wm[i] + c * W2[i];
    J[0] += 1; J[4] += 1; J[8] += 1;
}

static void newton_schulz(double *R) { /* R <- R (3I - R^T R)/2 */
    double P[9], Q[9];
    matTmul3(R, R, P);
    for (int i = 0; i < 9; i++) P[i] *= -0.5;
    P[0] += 1.5; P[4] += 1.5; P[8] += 1.5;
    matmul3(R, P, Q);
    memcpy(R, Q, sizeof Q);
}

/* (R', m') packed like Z, and p' = R v; c, o: the interval's compliance and offset rows (v, u) */
static void derivative(const double *Z, const double *n, const double *c, const double *o, double *dZ, double *dp) {
    const double *R = Z, *m = Z + 9;
    double v[3], u[3];
    for (int j = 0; j < 3; j++) {
        double a = R[j] * n[0] + R[3 + j] * n[1] + R[6 + j] * n[2];
        double b = R[j] * m[0] + R[3 + j] * m[1] + R[6 + j] * m[2];
        v[j] = c[j] * a + o[j];
        u[j] = c[3 + j] * b + o[3 + j];
    }
    for (int i = 0; i < 3; i++) {
        const double *r = R + 3 * i;
        dp[i] = r[0] * v[0] + r[1] * v[1] + r[2] * v[2];
        dZ[3 * i] = r[1] * u[2] - r[2] * u[1];
        dZ[3 * i + 1] = r[2] * u[0] - r[0] * u[2];
        dZ[3 * i + 2] = r[0] * u[1] - r[1] * u[0];
    }
    dZ[9] = n[1] * dp[2] - n[2] * dp[1];
    dZ[10] = n[2] * dp[0] - n[0] * dp[2];
    dZ[11] = n[0] * dp[1] - n[1] * dp[0];
}

/* One RK4 step over interval k from Z: the end state (its frame drawn toward SO(3) by one Newton-Schulz
   sweep) and the centerline's change */
static void rk4(const Rod *rod, int k, const double *Z, double *end, double *dq) {
    const int M = rod->M;
    const double h = rod->h[k], *c = rod->comp + 6 * k, *o = rod->off + 6 * k;
    const double *n0 = rod->nst + 3 * k, *n1 = rod->nst + 3 * (M + k), *n2 = rod->nst + 3 * (2 * M + k);
    double k1[W], k2[W], k3[W], k4[W], q1[3], q2[3], q3[3], q4[3], T[W];
    derivative(Z, n0, c, o, k1, q1);
    for (int i = 0; i < W; i++) T[i] = Z[i] + (h / 2) * k1[i];
    derivative(T, n1, c, o, k2, q2);
    for (int i = 0; i < W; i++) T[i] = Z[i] + (h / 2) * k2[i];
    derivative(T, n1, c, o, k3, q3);
    for (int i = 0; i < W; i++) T[i] = Z[i] + h * k3[i];
    derivative(T, n2, c, o, k4, q4);
    for (int i = 0; i < W; i++) T[i] = Z[i] + (h / 6) * (k1[i] + 2 * (k2[i] + k3[i]) + k4[i]);
    newton_schulz(T);
    memcpy(end, T, W * sizeof(double));
    for (int i = 0; i < 3; i++) dq[i] = (h / 6) * (q1[i] + 2 * (q2[i] + q3[i]) + q4[i]);
}

static void shoot(const Rod *rod, const double *R, const double *m, int jacobian, Shot *s) {
    const int M = rod->M;
    double sums[6] = {0, 0, 0, 0, 0, 0}, merit = 0, Z[W], end[W], dq[3], turned[9], wv[3];
    for (int k = 0; k < M; k++) {
        double *ahead = s->ahead + W * k, *defect = s->defect + 6 * k;
        memcpy(Z, R + 9 * k, 9 * sizeof(double));
        memcpy(Z + 9, m + 3 * k, 3 * sizeof(double));
        rk4(rod, k, Z, ahead, s->dp + 3 * k);
        if (jacobian) {
            double *G = s->G + 36 * k;
            for (int j = 0; j < 6; j++) {
                memcpy(Z, R + 9 * k, 9 * sizeof(double));
                memcpy(Z + 9, m + 3 * k, 3 * sizeof(double));
                if (j < 3) matmul3(R + 9 * k, rod->twists[j], Z);
                else Z[9 + j - 3] += rod->eps[j];
                rk4(rod, k, Z, end, dq);
                matTmul3(ahead, end, turned);
                vee_skew(turned, wv);
                for (int r = 0; r < 3; r++) {
                    G[6 * r + j] = wv[r] / rod->eps[j];
                    G[6 * (3 + r) + j] = (end[9 + r] - ahead[9 + r]) / rod->eps[j];
                }
            }
        }
        matTmul3(R + 9 * (k + 1), ahead, turned);
        vee_log(turned, defect);
        for (int r = 0; r < 3; r++) defect[3 + r] = ahead[9 + r] - m[3 * (k + 1) + r];
        for (int c = 0; c < 6; c++) {
            double x = defect[c] * rod->w[c];
            sums[c] += fabs(x);
            merit += x * x;
        }
    }
    double err = 0;
    for (int c = 0; c < 6; c++) err = sums[c] > err ? sums[c] : err;
    for (int r = 0; r < 3; r++) {
        double t = (s->ahead[W * (M - 1) + 9 + r] - rod->tip_moment[r]) / rod->ms;
        err = fabs(t) > err ? fabs(t) : err;
        merit += t * t;
    }
    if (!isfinite(merit)) err = merit = INFINITY;
    s->err = err;
    s->merit = merit;
}

/* The node changes dtheta (M+1 x 3), dm (M+1 x 3): node change = C dm(0) + e, carried along the nodes
   through the interval Jacobians, then the tip moment's 3x3 system for dm(0). 0 if it is singular. */
static int newton_step(const Rod *rod, const Shot *s, const double *m, double *CE, double *dth, double *dmv) {
    const int M = rod->M;
    double maxrot = 0;
    for (int k = 0; k < M; k++)
        for (int r = 0; r < 3; r++) maxrot = fabs(s->defect[6 * k + r]) > maxrot ? fabs(s->defect[6 * k + r]) : maxrot;
    memset(CE, 0, 24 * sizeof(double));
    for (int i = 0; i < 3; i++) CE[4 * (3 + i) + i] = 1;
    for (int k = 0; k < M; k++) {
        const double *defect = s->defect + 6 * k;
        double G[36], J[9];
        memcpy(G, s->G + 36 * k, sizeof G);
        if (maxrot > 1e-3) { /* exp(d_{k+1}) = exp(d_k) exp(G_k d_k): d_{k+1} ~ d_k + J_r(d_k)^-1 G_k d_k */
            right_jacobian_inv(defect, J);
            for (int r = 0; r < 3; r++)
                for (int c = 0; c < 6; c++)
                    G[6 * r + c] = J[3 * r] * s->G[36 * k + c] + J[3 * r + 1] * s->G[36 * k + 6 + c] +
                                   J[3 * r + 2] * s->G[36 * k + 12 + c];
        }
        const double *A = CE + 24 * k;
        double *B = CE + 24 * (k + 1);
        for (int r = 0; r < 6; r++)
            for (int c = 0; c < 4; c++) {
                double x = 0;
                for (int i = 0; i < 6; i++) x += G[6 * r + i] * A[4 * i + c];
                B[4 * r + c] = x;
            }
        for (int r = 0; r < 6; r++) B[4 * r + 3] += defect[r];
    }
    const double *E = CE + 24 * M;
    double A[3][4];
    for (int r = 0; r < 3; r++) {
        for (int c = 0; c < 3; c++) A[r][c] = E[4 * (3 + r) + c];
        A[r][3] = rod->tip_moment[r] - m[3 * M + r] - E[4 * (3 + r) + 3];
    }
    for (int c = 0; c < 3; c++) { /* Gaussian elimination, partial pivoting */
        int p = c;
        for (int r = c + 1; r < 3; r++)
            if (fabs(A[r][c]) > fabs(A[p][c])) p = r;
        if (A[p][c] == 0 || !isfinite(A[p][c])) return 0;
        for (int i = 0; i < 4; i++) {
            double t = A[c][i];
            A[c][i] = A[p][i];
            A[p][i] = t;
        }
        for (int r = c + 1; r < 3; r++) {
            double f = A[r][c] / A[c][c];
            for (int i = c; i < 4; i++) A[r][i] -= f * A[c][i];
        }
    }
    double dm0[3];
    for (int r = 2; r >= 0; r--) {
        double x = A[r][3];
        for (int i = r + 1; i < 3; i++) x -= A[r][i] * dm0[i];
        dm0[r] = x / A[r][r];
    }
    for (int k = 0; k <= M; k++) {
        const double *C = CE + 24 * k;
        for (int r = 0; r < 6; r++) {
            double x = C[4 * r] * dm0[0] + C[4 * r + 1] * dm0[1] + C[4 * r + 2] * dm0[2] + C[4 * r + 3];
            if (r < 3) dth[3 * k + r] = x;
            else dmv[3 * k + r - 3] = x;
        }
    }
    return 1;
}


/* Returns 1 converged (R, m, the shot in s: the solution), 0 not. *it: Newton steps as rod.py counts them. */
static int newton(const Rod *rod, double *R, double *m, double tol, int max_iter, Shot *s, Shot *trial,
                  double *work, int *it_out) {
    const int M = rod->M, N = M + 1;
    double *R_try = work, *m_try = R_try + 9 * N, *dth = m_try + 3 * N, *dmv = dth + 3 * N, *CE = dmv + 3 * N;
    double step[9];
    shoot(rod, R, m, 1, s);
    *it_out = 1;
    if (s->err < tol) return 1;
    int damped = 0;
    for (int it = 2; it < max_iter + 2; it++) {
        double sumG = 0;
        for (int i = 0; i < 36 * M; i++) sumG += s->G[i];
        if (!isfinite(sumG) || damped >= rod->stall_steps) break;
        if (!newton_step(rod, s, m, CE, dth, dmv)) break;
        int far = s->err > rod->far, found = 0;
        double big = 1e-300;
        for (int i = 0; i < 3 * N; i++) big = fabs(dth[i]) > big ? fabs(dth[i]) : big;
        double lam = rod->max_turn / big < 1.0 ? rod->max_turn / big : 1.0;
        for (int tries = 0; tries < 8; tries++) {
            for (int k = 0; k < N; k++) {
                double wv[3] = {lam * dth[3 * k], lam * dth[3 * k + 1], lam * dth[3 * k + 2]};
                rotation(wv, step);
                matmul3(R + 9 * k, step, R_try + 9 * k);
                for (int r = 0; r < 3; r++) m_try[3 * k + r] = m[3 * k + r] + lam * dmv[3 * k + r];
            }
            shoot(rod, R_try, m_try, far, trial);
            if (trial->merit < s->merit) {
                found = 1;
                break;
            }
            lam /= 2;
        }
        if (!found) break;
        damped = lam < 1 ? damped + 1 : 0;
        memcpy(R, R_try, 9 * N * sizeof(double));
        memcpy(m, m_try, 3 * N * sizeof(double));
        Shot t = *s;
        *s = *trial;
        *trial = t;
        *it_out = it;
        if (s->err < tol) return 1;
        if (!far) shoot(rod, R, m, 1, s);
    }
    return 0;
}

PyDoc_STRVAR(newton_doc,
"newton(h, comp, off, nst, tip_moment, ms, turn, tol, max_iter, (twist, max_turn, far, stall_steps), R, m, frames, p,\n"
"       m_nodes) -> (converged, iterations, err)\n\n"
"rod.py's multiple-shooting Newton iteration from the node frames R (M+1 x 3 x 3) and moments m (M+1 x 3), both\n"
"overwritten with the last iterate. ms and turn are the moment and rotation scales; the tuple holds rod.py's\n"
"_TWIST, MAX_TURN, FAR and STALL_STEPS. frames, p and m_nodes\n"
"(M+1 x 3 x 3, M+1 x 3, M+1 x 3) receive the shot solution: the clamp's frame and the intervals' ends (two more\n"
"sweeps toward SO(3)), the centerline from 0, and the moments.");

static PyObject *py_newton(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[14];
    double ms, turn, tol, twist, max_turn, far;
    int max_iter, stall_steps;
    if (!PyArg_ParseTuple(args, "OOOOOdddi(dddi)OOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &ms, &turn, &tol, &max_iter,
                          &twist, &max_turn, &far, &stall_steps, &o[9], &o[10], &o[11], &o[12], &o[13]))
        return NULL;
    Buf b[14];
    memset(b, 0, sizeof b);
    PyObject *result = NULL;
    Py_buffer hb;
    if (PyObject_GetBuffer(o[0], &hb, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t M = hb.len / 8, N = M + 1;
    PyBuffer_Release(&hb);
    const Py_ssize_t sizes[14] = {M, 6 * M, 6 * M, 9 * M, 3, 0, 0, 0, 0, 9 * N, 3 * N, 9 * N, 3 * N, 3 * N};
    const char *names[14] = {"h", "comp", "off", "nst", "tip_moment", "", "", "", "", "R", "m", "frames", "p", "m_nodes"};
    int ok = M > 0;
    if (!ok) PyErr_SetString(PyExc_ValueError, "h: no intervals");
    for (int i = 0; ok && i < 14; i++)
        if (i < 5 || i >= 9) ok = take(o[i], &b[i], sizes[i], "d", i >= 9, names[i]);
    double *mem = NULL;
    if (ok) {
        Rod rod = {(int)M, b[0].b.buf, b[1].b.buf, b[2].b.buf, b[3].b.buf, b[4].b.buf, {0}, {0}, ms, {{0}},
                   max_turn, far, stall_steps};
        for (int j = 0; j < 3; j++) {
            double wv[3] = {0, 0, 0};
            rod.eps[j] = twist;
            rod.eps[3 + j] = 1e-7 * ms;
            rod.w[j] = 1 / turn;
            rod.w[3 + j] = 1 / ms;
            wv[j] = twist;
            rotation(wv, rod.twists[j]);
        }
        Py_ssize_t per_shot = (W + 3 + 36 + 6) * M;
        mem = malloc(sizeof(double) * (2 * per_shot + 18 * N + 24 * N));
        if (!mem) {
            PyErr_NoMemory();
        } else {
            Shot s = {mem, mem + W * M, mem + (W + 3) * M, mem + (W + 39) * M, 0, 0}, trial = s;
            trial.ahead += per_shot; trial.dp += per_shot; trial.G += per_shot; trial.defect += per_shot;
            double *R = b[9].b.buf, *m = b[10].b.buf, *frames = b[11].b.buf, *p = b[12].b.buf, *mn = b[13].b.buf;
            int converged, it;
            Py_BEGIN_ALLOW_THREADS
            converged = newton(&rod, R, m, tol, max_iter, &s, &trial, mem + 2 * per_shot, &it);
            memcpy(frames, R, 9 * sizeof(double));
            memcpy(mn, m, 3 * sizeof(double));
            memset(p, 0, 3 * sizeof(double));
            for (Py_ssize_t k = 0; k < M; k++) {
                memcpy(frames + 9 * (k + 1), s.ahead + W * k, 9 * sizeof(double));
                memcpy(mn + 3 * (k + 1), s.ahead + W * k + 9, 3 * sizeof(double));
                for (int r = 0; r < 3; r++) p[3 * (k + 1) + r] = p[3 * k + r] + s.dp[3 * k + r];
            }
            for (Py_ssize_t k = 0; k < N; k++) {
                newton_schulz(frames + 9 * k);
                newton_schulz(frames + 9 * k);
            }
            Py_END_ALLOW_THREADS
            result = Py_BuildValue("Oid", converged ? Py_True : Py_False, it, s.err);
        }
    }
    free(mem);
    for (int i = 0; i < 14; i++)
        if (b[i].held) PyBuffer_Release(&b[i].b);
    return result;
}

static PyMethodDef methods[] = {{"newton", py_newton, METH_VARARGS, newton_doc}, {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_rodkernel",
                                    "The rod solver's Newton iteration, compiled (backend_sim/rod.py).", -1, methods};

PyMODINIT_FUNC PyInit__rodkernel(void) { return PyModule_Create(&module); }
