/* The dynamic rod's time step (backend_sim/rod_dynamics.py `PlanarRod.step`), compiled.

The same discrete-gradient step, iteration for iteration: the force F(q0, q1) and its exact Jacobian as
`PlanarRod._force` writes them (element blocks coupling nodes e, e+1 and the angle of element e; joint
blocks coupling neighbouring angles), plus the mass term, solved by a banded LU with partial pivoting; the update
damped by Deuflhard's natural monotonicity test, as in Python, but with the Jacobian's factors reused for
the test's solves; before it what the step needs of q0 (`_constants`) and the first guess (`_predict`), and
after it the velocities. Unknowns x = (y_1..y_N, z_1..z_N, theta_0..theta_{N-1}), float64, C-contiguous.
No Python objects are touched inside the loop, so it runs without the GIL.
*/
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "_buffers.h"

typedef struct {
    int N;
    double ds, Sy, Sz, B, kappa0, a;                   /* kappa0: the drive's reference curvature */
    const double *joint, *loads, *r0, *th0, *n0, *m0; /* N; 2 x N (external forces on the nodes); 2 x N; N; 2 x N; N */
} Rod;

/* The Jacobian is banded once the unknowns are taken node by node: (y_{e+1}, z_{e+1}, theta_e) at 3e, 3e+1,
   3e+2. An element then couples unknowns at most BAND apart, a joint 3. It is stored by rows, each row from
   BAND left of the diagonal to 2 BAND right of it (room for the LU's fill-in from its row interchanges). */
#define BAND 5
#define WIDTH (3 * BAND + 1)
#define AT(A, i, j) (A)[(size_t)(i) * WIDTH + (size_t)((j) - (i) + BAND)]
static inline int banded(int i, int N) { return i < N ? 3 * i : i < 2 * N ? 3 * (i - N) + 1 : 3 * (i - 2 * N) + 2; }

/* F(q0, x) into F (3N) and, when J is not NULL, dF/dx into J (banded, zeroed here) */
static void force(const Rod *r, const double *x, double *F, double *J) {
    const int N = r->N, n = 3 * N;
    const double ds = r->ds, a = r->a;
    const double *th1 = x + 2 * N;
    if (J) memset(J, 0, sizeof(double) * n * WIDTH);
    for (int i = 0; i < n; i++) F[i] = 0.0;
    for (int e = 0; e < N; e++) {
        double r1y = (x[e] - (e ? x[e - 1] : 0.0)) / ds, r1z = (x[N + e] - (e ? x[N + e - 1] : 0.0)) / ds;
        double t1 = th1[e], tm = 0.5 * (t1 + r->th0[e]), psi = 0.5 * (t1 - r->th0[e]);
        double c1 = cos(t1), s1 = sin(t1), cm = cos(tm), sm = sin(tm), cp = cos(psi), sp = sin(psi);
        double sig1y = c1 * r1y - s1 * r1z, sig1z = s1 * r1y + c1 * r1z - 1.0;
        double ny = r->n0[e] + a * r->Sy * sig1y, nz = r->n0[N + e] + a * r->Sz * sig1z;
        double Qny = cm * ny + sm * nz, Qnz = cm * nz - sm * ny;
        double rby = 0.5 * (r->r0[e] + r1y), rbz = 0.5 * (r->r0[N + e] + r1z);
        double sc = psi == 0.0 ? 1.0 : sp / psi;
        double rQpn = rby * Qnz - rbz * Qny;
        double fy = cp * Qny, fz = cp * Qnz; /* pulls node e+1 (unknown e), pushes node e (unknown e-1) */
        F[e] += fy;
        F[N + e] += fz;
        if (e) {
            F[e - 1] -= fy;
            F[N + e - 1] -= fz;
        }
        F[2 * N + e] += ds * sc * rQpn;
        if (!J) continue;
        double ny_ry = a * r->Sy * c1, ny_rz = -a * r->Sy * s1, nz_ry = a * r->Sz * s1, nz_rz = a * r->Sz * c1;
        double ny_t = -a * r->Sy * (sig1z + 1.0), nz_t = a * r->Sz * sig1y;
        double Dr[2][2] = {{cp * (cm * ny_ry + sm * nz_ry), cp * (cm * ny_rz + sm * nz_rz)},
                           {cp * (cm * nz_ry - sm * ny_ry), cp * (cm * nz_rz - sm * ny_rz)}};
        double Dt[2] = {0.5 * (cp * Qnz - sp * Qny) + cp * (cm * ny_t + sm * nz_t),
                        -0.5 * (cp * Qny + sp * Qnz) + cp * (cm * nz_t - sm * ny_t)};
        double rQpy = -rby * sm - rbz * cm, rQpz = rby * cm - rbz * sm;
        double gr[2] = {sc * (0.5 * Qnz + rQpy * ny_ry + rQpz * nz_ry), sc * (-0.5 * Qny + rQpy * ny_rz + rQpz * nz_rz)};
        double dsc = fabs(psi) < 1e-3 ? -psi / 3 : (cp - sc) / psi;
        double gt = 0.5 * dsc * rQpn + sc * (-0.5 * (rby * Qny + rbz * Qnz) + rQpy * ny_t + rQpz * nz_t);
        /* the element's unknowns: node e (clamped for e = 0: -1), node e+1, its angle */
        int dof[5] = {e - 1, N + e - 1, e, N + e, 2 * N + e};
        if (e == 0) dof[0] = dof[1] = -1;
        double blk[5][5];
        for (int ra = 0; ra < 2; ra++)
            for (int rb = 0; rb < 2; rb++) {
                for (int ca = 0; ca < 2; ca++)
                    for (int cb = 0; cb < 2; cb++) blk[2 * ra + rb][2 * ca + cb] = (ra == ca ? 1 : -1) * Dr[rb][cb] / ds;
                blk[2 * ra + rb][4] = (ra ? 1 : -1) * Dt[rb];
                blk[4][2 * ra + rb] = (ra ? 1 : -1) * gr[rb];
            }
        blk[4][4] = ds * gt;
        for (int i = 0; i < 5; i++)
            for (int k = 0; k < 5; k++)
                if (dof[i] >= 0 && dof[k] >= 0) AT(J, banded(dof[i], N), banded(dof[k], N)) += blk[i][k];
    }
    for (int k = 0; k < N; k++) { /* the external forces, and the joints' moments */
        F[k] -= r->loads[k];
        F[N + k] -= r->loads[N + k];
    }
    for (int j = 0; j < N; j++) { /* joint j: between element j-1 (the clamp frame for j = 0) and j */
        double moment = r->m0[j] + a * r->B * (th1[j] - (j ? th1[j - 1] : 0.0)) / r->joint[j];
        F[2 * N + j] += moment;
        if (j) F[2 * N + j - 1] -= moment;
        if (!J) continue;
        double w = a * r->B / r->joint[j];
        int t = banded(2 * N + j, N), u = j ? banded(2 * N + j - 1, N) : 0; /* theta_j, theta_{j-1} */
        AT(J, t, t) += w;
        if (j) {
            AT(J, u, u) += w;
            AT(J, u, t) -= w;
            AT(J, t, u) -= w;
        }
    }
}


/* in place, partial pivoting within the band (as LAPACK's dgbtrf): the multipliers stay where they were
   computed, the row interchanges apply to the columns from k on; 0 when singular */
static int lu(double *A, int *piv, int n) {
    for (int k = 0; k < n; k++) {
        int last = k + BAND < n - 1 ? k + BAND : n - 1, right = k + 2 * BAND < n - 1 ? k + 2 * BAND : n - 1;
        int p = k;
        for (int i = k + 1; i <= last; i++)
            if (fabs(AT(A, i, k)) > fabs(AT(A, p, k))) p = i;
        piv[k] = p;
        if (AT(A, p, k) == 0.0) return 0;
        if (p != k)
            for (int c = k; c <= right; c++) {
                double t = AT(A, k, c);
                AT(A, k, c) = AT(A, p, c);
                AT(A, p, c) = t;
            }
        double inv = 1.0 / AT(A, k, k);
        for (int i = k + 1; i <= last; i++) {
            double f = AT(A, i, k) *= inv;
            if (f != 0.0)
                for (int c = k + 1; c <= right; c++) AT(A, i, c) -= f * AT(A, k, c);
        }
    }
    return 1;
}

/* b <- A^-1 b, b in the unknowns' own order (y.., z.., theta..); tmp: n values */
static void lu_solve(const double *A, const int *piv, int N, double *b, double *tmp) {
    const int n = 3 * N;
    for (int i = 0; i < n; i++) tmp[banded(i, N)] = b[i];
    for (int k = 0; k < n; k++) {
        double t = tmp[k];
        tmp[k] = tmp[piv[k]];
        tmp[piv[k]] = t;
        int last = k + BAND < n - 1 ? k + BAND : n - 1;
        for (int i = k + 1; i <= last; i++) tmp[i] -= AT(A, i, k) * tmp[k];
    }
    for (int i = n - 1; i >= 0; i--) {
        int right = i + 2 * BAND < n - 1 ? i + 2 * BAND : n - 1;
        for (int c = i + 1; c <= right; c++) tmp[i] -= AT(A, i, c) * tmp[c];
        tmp[i] /= AT(A, i, i);
    }
    for (int i = 0; i < n; i++) b[i] = tmp[banded(i, N)];
}

/* mass (x - target) + F(x), the step's residual */
static void residual(const Rod *r, const double *x, const double *mass, const double *target, double *out) {
    force(r, x, out, NULL);
    for (int i = 0; i < 3 * r->N; i++) out[i] += mass[i] * (x[i] - target[i]);
}

static double scaled_max(const double *dx, const double *scale, int n) {
    double m = 0.0;
    for (int i = 0; i < n; i++) m = fmax(m, fabs(dx[i]) / scale[i]);
    return m;
}

PyDoc_STRVAR(step_doc,
"step(x0, v0, dt, retardation, constants, joint, loads, mass, scale, tol, max_iter, x1, v1) -> iterations\n\n"
"PlanarRod.step from x0, v0 (3N float64): what q0 gives the step (`_constants`), the first guess (`_predict`),\n"
"Newton on mass (2/dt^2) (x - x0 - dt v0) + F(q0, x) = 0, and the velocities; constants = (N, ds, Sy, Sz, B,\n"
"kappa0), joint N, loads 2 x N (`_loads`), mass and scale 3N. Writes x1, v1 (3N) and returns the iterations\n"
"taken, or -1 past max_iter (or at a singular Jacobian), x1 and v1 then unspecified.");

static PyObject *py_step(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[10];
    Rod rod;
    double dt, retardation, tol;
    int max_iter;
    if (!PyArg_ParseTuple(args, "OOdd(iddddd)OOOOdiOO", &o[0], &o[1], &dt, &retardation, &rod.N, &rod.ds, &rod.Sy,
                          &rod.Sz, &rod.B, &rod.kappa0, &o[2], &o[3], &o[4], &o[5], &tol, &max_iter, &o[6], &o[7]))
        return NULL;
    if (rod.N < 1 || rod.N > 1000 || !(rod.ds > 0) || !(dt > 0)) {
        PyErr_SetString(PyExc_ValueError, "constants: N in [1, 1000] and ds > 0; dt > 0");
        return NULL;
    }
    const int N = rod.N, n = 3 * N;
    Buf b[8];
    memset(b, 0, sizeof b);
    static const char *names[8] = {"x0", "v0", "joint", "loads", "mass", "scale", "x1", "v1"};
    const Py_ssize_t sizes[8] = {n, n, N, 2 * N, n, n, n, n};
    int ok = 1;
    for (int i = 0; i < 8 && ok; i++) ok = take(o[i], &b[i], sizes[i], "d", i >= 6, names[i]);
    PyObject *result = NULL;
    double *work = ok ? malloc(sizeof(double) * ((size_t)n * WIDTH + 10 * (size_t)n)) : NULL;
    int *piv = ok ? malloc(sizeof(int) * (size_t)n) : NULL;
    if (ok && (!work || !piv)) {
        PyErr_NoMemory();
        ok = 0;
    }
    if (ok) {
        const double *x0 = b[0].b.buf, *v0 = b[1].b.buf, *mass_diag = b[4].b.buf, *scale = b[5].b.buf;
        double *x = b[6].b.buf, *v1 = b[7].b.buf;
        rod.joint = b[2].b.buf;
        rod.loads = b[3].b.buf;
        double *J = work, *dx = J + (size_t)n * WIDTH, *trial = dx + n, *check = trial + n, *target = check + n,
               *mass = target + n, *r0 = mass + n, *n0 = r0 + 2 * N, *m0 = n0 + 2 * N,
               *tmp = m0 + N;
        int it = 0, done = 0;
        Py_BEGIN_ALLOW_THREADS
        /* q0 (`_constants`): the internal force S (1/2 - tau/dt) sigma0, the moment B ((1/2 - tau/dt) kappa(q0) -
           kappa0) */
        const double k_rate = retardation / dt;
        rod.a = 0.5 + k_rate;
        rod.th0 = x0 + 2 * N;
        rod.r0 = r0;
        rod.n0 = n0;
        rod.m0 = m0;
        double ycum = 0.0, zcum = 0.0;
        for (int e = 0; e < N; e++) {
            r0[e] = (x0[e] - (e ? x0[e - 1] : 0.0)) / rod.ds;
            r0[N + e] = (x0[N + e] - (e ? x0[N + e - 1] : 0.0)) / rod.ds;
            double c0 = cos(rod.th0[e]), s0 = sin(rod.th0[e]);
            double sy = c0 * r0[e] - s0 * r0[N + e], sz = s0 * r0[e] + c0 * r0[N + e] - 1.0;
            n0[e] = rod.Sy * (0.5 - k_rate) * sy;
            n0[N + e] = rod.Sz * (0.5 - k_rate) * sz;
            m0[e] = rod.B * ((0.5 - k_rate) * (rod.th0[e] - (e ? rod.th0[e - 1] : 0.0)) / rod.joint[e] - rod.kappa0);
            /* the first guess (`_predict`): angles advanced by omega dt, nodes re-chained with the strains kept */
            double th = rod.th0[e] + dt * v0[2 * N + e], c = cos(th), s = sin(th);
            ycum += rod.ds * (c * sy + s * (1 + sz));
            zcum += rod.ds * (-s * sy + c * (1 + sz));
            x[e] = ycum;
            x[N + e] = zcum;
            x[2 * N + e] = th;
        }
        for (int i = 0; i < n; i++) {
            mass[i] = 2.0 / (dt * dt) * mass_diag[i];
            target[i] = x0[i] + dt * v0[i];
        }
        for (it = 1; it <= max_iter && !done; it++) {
            force(&rod, x, dx, J);
            for (int i = 0; i < n; i++) {
                AT(J, banded(i, N), banded(i, N)) += mass[i];
                dx[i] += mass[i] * (x[i] - target[i]);
            }
            if (!lu(J, piv, n)) break;
            lu_solve(J, piv, N, dx, tmp);
            double size = scaled_max(dx, scale, n);
            if (size < tol || size < 1e-2) { /* converged, or the quadratic regime: the full step */
                for (int i = 0; i < n; i++) x[i] -= dx[i];
                done = size < tol;
                continue;
            }
            for (double lam = 1.0; lam > 1e-3; lam /= 2) {
                for (int i = 0; i < n; i++) trial[i] = x[i] - lam * dx[i];
                residual(&rod, trial, mass, target, check);
                lu_solve(J, piv, N, check, tmp);
                if (scaled_max(check, scale, n) <= (1 - lam / 4) * size) break;
            }
            memcpy(x, trial, sizeof(double) * n);
        }
        for (int i = 0; i < n; i++) v1[i] = 2.0 / dt * (x[i] - x0[i]) - v0[i];
        Py_END_ALLOW_THREADS
        result = PyLong_FromLong(done ? it - 1 : -1);
    }
    free(work);
    free(piv);
    for (int i = 0; i < 8; i++)
        if (b[i].held) PyBuffer_Release(&b[i].b);
    return result;
}

static PyMethodDef methods[] = {{"step", py_step, METH_VARARGS, step_doc}, {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_dynkernel",
                                    "The dynamic rod's time step, compiled (backend_sim/rod_dynamics.py).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__dynkernel(void) { return PyModule_Create(&module); }
