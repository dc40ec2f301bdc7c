/* The dynamic rods' time steps, compiled: the planar rod's (backend_sim/rod_dynamics.py `PlanarRod.step`) here,
the 3-D rod's (backend_sim/rod_dynamics_3d.py `SpatialRod.step`) in the second half of the file.

The planar step: the same discrete-gradient step, iteration for iteration: the force F(q0, q1) and its exact Jacobian as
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

/* ===== The 3-D rod's step (backend_sim/rod_dynamics_3d.py `SpatialRod.step`) =====

The same discrete-gradient step and damped Newton as SpatialRod.step, iterate for iterate. Inside, the unknowns
go element by element: block e holds node e+1 and the directors d1, d2, d3 of element e, 12 values (QB), each
a "3-block" b: 4e for the node, 4e + 1 + k for director k. The multipliers, 6 an element, are kept apart.

Each evaluation records every strain's gradient (at the step's midpoint and at the iterate) and its Hessian on
a tape: the forces' Jacobian in q is Jqq = mass + sum of a C gm g1^T + the Hessians weighted by the stresses
and multipliers, and the tape is what multiplies by it and what assembles its reduction.

The Newton system [Jqq Gm^T; G1 0] (dq, dl) = (F, g) is solved with the constraints eliminated element by
element, exactly. With X an element's frame at the iterate and M at the step's midpoint:
- G1 dD = g holds for dD = 1/2 X^-T C (C: g as a symmetric 3 x 3) plus any X^-T skew(theta) (Z theta);
- the rows of an element's directors, projected on M^-T skew(.) (W), lose the multipliers, as Gm W = 0;
- that leaves 6 unknowns an element (node, theta): W^T Jqq Z, block tridiagonal in 6 x 6 blocks, solved by
  block LU with partial pivoting inside each diagonal block; the multipliers then follow from the directors'
  rows, Gm^T dl = M L (L the symmetric matrix of dl): L = M^-1 (F - Jqq dq) there. */
#define QB 12

typedef struct {
    int N;
    double h, S[3], B[3], a;
    double *mass, *target, *loads, *base, *stiff; /* block order (12N), and 6N for the elastic strains */
    const double *joint, *q0;
} Spatial;

typedef struct {
    int b;
    double gm[3], g1[3];
} Grad; /* a strain's gradient on 3-block b, at the step's midpoint and at the iterate */

typedef struct {
    int n, nh;
    double stiff; /* a C of an elastic strain; 0 for a constraint, whose gradients the elimination takes */
    Grad g[4];
    int hu[2], hw[2];
    double hc[2]; /* the weighted Hessian: hc I at (hu, hw) and at (hw, hu) */
} Strain;

typedef struct { /* one element's reduction */
    double Y[9], Minv[9], Z[27], W[27];  /* Y = X^-T; Z, W: 9 x 3, director a's row i at 3a + i */
    double A[36], Bl[36], Cu[36], X[36]; /* reduced blocks: diagonal (then its LU), to e-1, to e+1; X = A^-1 Cu */
    double inv[6];                       /* A's LU: the reciprocals of U's diagonal, and the row swaps */
    int piv[6];
} Elem;

static const double ZERO3[3] = {0, 0, 0}, EYE3[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
static const int BEND_AB[3][2] = {{2, 1}, {0, 2}, {1, 0}};                         /* kappa_c from R_ab - R_ba */
static const int PAIRS[6][2] = {{0, 0}, {1, 1}, {2, 2}, {0, 1}, {0, 2}, {1, 2}}; /* the constraints d_a . d_b */

static inline double dot3(const double *u, const double *w) { return u[0] * w[0] + u[1] * w[1] + u[2] * w[2]; }

static void grad(Strain *st, int b, double c, const double *m, const double *one) {
    Grad *g = &st->g[st->n++];
    g->b = b;
    for (int k = 0; k < 3; k++) {
        g->gm[k] = c * m[k];
        g->g1[k] = c * one[k];
    }
}

static void hess(Strain *st, int u, int w, double c) {
    st->hu[st->nh] = u;
    st->hw[st->nh] = w;
    st->hc[st->nh++] = c;
}

/* an elastic strain at the iterate: its stress and forces, and what the tape keeps (its Hessian was per unit
   stress) */
static void elastic(const Spatial *s, int idx, double eps1, Strain *st, double *F, double *eps) {
    if (eps) eps[idx] = eps1;
    const double stress = s->base[idx] + s->a * s->stiff[idx] * eps1;
    for (int i = 0; i < st->n; i++)
        for (int k = 0; k < 3; k++) F[3 * st->g[i].b + k] += stress * st->g[i].gm[k];
    st->stiff = s->a * s->stiff[idx];
    for (int i = 0; i < st->nh; i++) st->hc[i] *= 0.5 * stress; /* the midpoint gradient's share: 1/2 */
}

/* The step's residual at (q, lam): forces F (12N) and constraints g (6N); with tape, every strain recorded there;
   with eps, the elastic strains at q (6N), and without F those alone. qm: 12N of work (the midpoint). Returns
   the tape's end. */
static Strain *spatial_equations(const Spatial *s, const double *q, const double *lam, double *F, double *g,
                                 Strain *tape, double *eps, double *qm) {
    const int N = s->N, n = QB * N;
    const double h = s->h;
    Strain scratch, *st; /* on the tape, or nowhere */
    for (int i = 0; F && i < n; i++) {
        qm[i] = 0.5 * (s->q0[i] + q[i]);
        F[i] = s->mass[i] * (q[i] - s->target[i]) - s->loads[i];
    }
    for (int e = 0; e < N; e++) { /* stretch and shear: sigma_k = d_k . (p_{e+1} - p_e)/h - delta_k3 */
        const double *P1 = q + QB * e, *Pm = qm + QB * e;
        const double *p1 = e ? q + QB * (e - 1) : ZERO3, *pm = e ? qm + QB * (e - 1) : ZERO3;
        double r1[3], rm[3];
        for (int k = 0; k < 3; k++) {
            r1[k] = (P1[k] - p1[k]) / h;
            rm[k] = F ? (Pm[k] - pm[k]) / h : 0.0;
        }
        for (int k = 0; k < 3; k++) {
            const double *d1 = q + QB * e + 3 + 3 * k, *dm = qm + QB * e + 3 + 3 * k;
            if (!F) {
                eps[3 * e + k] = dot3(d1, r1) - (k == 2);
                continue;
            }
            st = tape ? tape++ : &scratch;
            st->n = st->nh = 0;
            grad(st, 4 * e + 1 + k, 1.0, rm, r1);
            grad(st, 4 * e, 1.0 / h, dm, d1);
            hess(st, 4 * e + 1 + k, 4 * e, 1.0 / h);
            if (e) {
                grad(st, 4 * (e - 1), -1.0 / h, dm, d1);
                hess(st, 4 * e + 1 + k, 4 * (e - 1), -1.0 / h);
            }
            elastic(s, 3 * e + k, dot3(d1, r1) - (k == 2), st, F, eps);
        }
    }
    for (int j = 0; j < N; j++) { /* bending and twist at joint j: f (m_a . P_b - m_b . P_a), m the frame before */
        const double f = 0.5 / s->joint[j];
        for (int c = 0; c < 3; c++) {
            const int a = BEND_AB[c][0], b = BEND_AB[c][1];
            const double *Pa1 = q + QB * j + 3 + 3 * a, *Pb1 = q + QB * j + 3 + 3 * b;
            const double *Pam = qm + QB * j + 3 + 3 * a, *Pbm = qm + QB * j + 3 + 3 * b;
            const double *ma1 = j ? q + QB * (j - 1) + 3 + 3 * a : EYE3[a], *mb1 = j ? q + QB * (j - 1) + 3 + 3 * b : EYE3[b];
            const double *mam = j ? qm + QB * (j - 1) + 3 + 3 * a : EYE3[a], *mbm = j ? qm + QB * (j - 1) + 3 + 3 * b : EYE3[b];
            if (!F) {
                eps[3 * N + 3 * j + c] = f * (dot3(ma1, Pb1) - dot3(mb1, Pa1));
                continue;
            }
            st = tape ? tape++ : &scratch;
            st->n = st->nh = 0;
            grad(st, 4 * j + 1 + b, f, mam, ma1);
            grad(st, 4 * j + 1 + a, -f, mbm, mb1);
            if (j) {
                grad(st, 4 * (j - 1) + 1 + a, f, Pbm, Pb1);
                grad(st, 4 * (j - 1) + 1 + b, -f, Pam, Pa1);
                hess(st, 4 * (j - 1) + 1 + a, 4 * j + 1 + b, f);
                hess(st, 4 * (j - 1) + 1 + b, 4 * j + 1 + a, -f);
            }
            elastic(s, 3 * N + 3 * j + c, f * (dot3(ma1, Pb1) - dot3(mb1, Pa1)), st, F, eps);
        }
    }
    if (!F) return tape;
    for (int e = 0; e < N; e++) /* the constraints, and their forces Gm^T lam */
        for (int p = 0; p < 6; p++) {
            const int a = PAIRS[p][0], b = PAIRS[p][1];
            const double *da = q + QB * e + 3 + 3 * a, *db = q + QB * e + 3 + 3 * b;
            const double *dam = qm + QB * e + 3 + 3 * a, *dbm = qm + QB * e + 3 + 3 * b;
            const double l = lam[6 * e + p];
            g[6 * e + p] = dot3(da, db) - (a == b);
            for (int k = 0; k < 3; k++) {
                F[QB * e + 3 + 3 * a + k] += l * dbm[k];
                F[QB * e + 3 + 3 * b + k] += l * dam[k];
            }
            if (tape) {
                tape->n = 0;
                tape->nh = 1;
                tape->stiff = 0.0;
                tape->hu[0] = 4 * e + 1 + a;
                tape->hw[0] = 4 * e + 1 + b;
                tape->hc[0] = 0.5 * l;
                tape++;
            }
        }
    return tape;
}

/* out = Jqq v, from the tape */
static void jmul(int n, const double *restrict mass, const Strain *tape, const Strain *end, const double *restrict v,
                 double *restrict out) {
    for (int i = 0; i < n; i++) out[i] = mass[i] * v[i];
    for (const Strain *st = tape; st < end; st++) {
        if (st->stiff != 0.0) {
            double s1 = 0.0;
            for (int i = 0; i < st->n; i++) s1 += dot3(st->g[i].g1, v + 3 * st->g[i].b);
            s1 *= st->stiff;
            for (int i = 0; i < st->n; i++) {
                double *restrict o = out + 3 * st->g[i].b;
                const double *gm = st->g[i].gm;
                o[0] += s1 * gm[0];
                o[1] += s1 * gm[1];
                o[2] += s1 * gm[2];
            }
        }
        for (int i = 0; i < st->nh; i++) {
            const double c = st->hc[i];
            double *restrict ou = out + 3 * st->hu[i], *restrict ow = out + 3 * st->hw[i];
            const double *vu = v + 3 * st->hu[i], *vw = v + 3 * st->hw[i];
            for (int k = 0; k < 3; k++) {
                ou[k] += c * vw[k];
                ow[k] += c * vu[k];
            }
        }
    }
}

static int inv3(const double *A, double *out) { /* row major; 0 when singular */
    out[0] = A[4] * A[8] - A[5] * A[7];
    out[1] = A[2] * A[7] - A[1] * A[8];
    out[2] = A[1] * A[5] - A[2] * A[4];
    out[3] = A[5] * A[6] - A[3] * A[8];
    out[4] = A[0] * A[8] - A[2] * A[6];
    out[5] = A[2] * A[3] - A[0] * A[5];
    out[6] = A[3] * A[7] - A[4] * A[6];
    out[7] = A[1] * A[6] - A[0] * A[7];
    out[8] = A[0] * A[4] - A[1] * A[3];
    double det = A[0] * out[0] + A[1] * out[3] + A[2] * out[6];
    if (det == 0.0 || !isfinite(det)) return 0;
    for (int i = 0; i < 9; i++) out[i] /= det;
    return 1;
}

static void frame(const double *q, int e, double *X) { /* element e's directors as the columns of X */
    for (int i = 0; i < 3; i++)
        for (int a = 0; a < 3; a++) X[3 * i + a] = q[QB * e + 3 + 3 * a + i];
}

/* Z (9 x 3) from Y: director a moves by -Y [e_a]x theta, i.e. column j of Z_a is -eps_{kaj} Y e_k (k the third) */
static void tangent(const double *Y, double *Z) {
    for (int a = 0; a < 3; a++)
        for (int j = 0; j < 3; j++) {
            const int k = 3 - a - j;
            const double sign = j == (a + 1) % 3 ? -1.0 : 1.0; /* -eps_{kaj}, a != j */
            for (int i = 0; i < 3; i++) Z[(3 * a + i) * 3 + j] = a == j ? 0.0 : sign * Y[3 * i + k];
        }
}

/* the reduced 6 x 6 block holding reduced 3-blocks r (row) and c (column): 2e the node, 2e + 1 theta_e */
static double *rblock(Elem *E, int r, int c) {
    Elem *row = &E[r / 2];
    double *blk = c / 2 < r / 2 ? row->Bl : c / 2 > r / 2 ? row->Cu : row->A;
    return blk + (r % 2) * 18 + (c % 2) * 3;
}

/* a strain's gradient block reduced: a node's as it is, director a's of element e to theta_e (W^T gm, Z^T g1) */
static void project(const Elem *E, const Grad *g, Grad *out) {
    const int e = g->b / 4, a = g->b % 4 - 1;
    if (a < 0) {
        *out = *g;
        out->b = 2 * e;
        return;
    }
    out->b = 2 * e + 1;
    for (int j = 0; j < 3; j++) {
        out->gm[j] = out->g1[j] = 0.0;
        for (int i = 0; i < 3; i++) {
            out->gm[j] += E[e].W[(3 * a + i) * 3 + j] * g->gm[i];
            out->g1[j] += E[e].Z[(3 * a + i) * 3 + j] * g->g1[i];
        }
    }
}

/* c T_u^T Z_w into the reduced block of (u, w) for a node u or w: the identity on a node, W or Z on a director
   (two directors: `weigh`) */
static void add_node_hessian(Elem *E, int u, int w, double c) {
    const int eu = u / 4, au = u % 4 - 1, ew = w / 4, aw = w % 4 - 1;
    double *m = rblock(E, 2 * eu + (au >= 0), 2 * ew + (aw >= 0));
    if (au < 0 && aw < 0)
        for (int i = 0; i < 3; i++) m[i * 6 + i] += c;
    else if (au < 0)
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) m[i * 6 + j] += c * E[ew].Z[(3 * aw + i) * 3 + j];
    else
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) m[i * 6 + j] += c * E[eu].W[(3 * au + j) * 3 + i];
}

/* out (the theta-theta corner of a reduced block) += W^T (H x I) Z: the directors' Hessians between two
   elements, H their coefficients by director pair (ht: H transposed) */
static void weigh(const double *W, const double *H, int ht, const double *Z, double *out) {
    double T[27];
    for (int a = 0; a < 3; a++)
        for (int m = 0; m < 9; m++) {
            const int i = m / 3, j = m % 3;
            double v = 0.0;
            for (int b = 0; b < 3; b++) v += (ht ? H[3 * b + a] : H[3 * a + b]) * Z[(3 * b + i) * 3 + j];
            T[(3 * a + i) * 3 + j] = v;
        }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) {
            double v = 0.0;
            for (int m = 0; m < 9; m++) v += W[m * 3 + i] * T[m * 3 + j];
            out[i * 6 + j] += v;
        }
}

/* in place, partial pivoting, whole rows swapped; inv: the reciprocals of U's diagonal. 0 when singular */
static int lu6(double *A, int *piv, double *inv) {
    for (int k = 0; k < 6; k++) {
        int p = k;
        for (int i = k + 1; i < 6; i++)
            if (fabs(A[i * 6 + k]) > fabs(A[p * 6 + k])) p = i;
        piv[k] = p;
        if (A[p * 6 + k] == 0.0 || !isfinite(A[p * 6 + k])) return 0;
        if (p != k)
            for (int c = 0; c < 6; c++) {
                double t = A[k * 6 + c];
                A[k * 6 + c] = A[p * 6 + c];
                A[p * 6 + c] = t;
            }
        inv[k] = 1.0 / A[k * 6 + k];
        for (int i = k + 1; i < 6; i++) {
            double f = A[i * 6 + k] *= inv[k];
            for (int c = k + 1; c < 6; c++) A[i * 6 + c] -= f * A[k * 6 + c];
        }
    }
    return 1;
}

/* B <- A^-1 B for B 6 x m (row major, m columns), A from lu6: the swaps first (whole rows were swapped) */
static void lu6_solve(const double *A, const int *piv, const double *inv, double *B, int m) {
    for (int k = 0; k < 6; k++)
        if (piv[k] != k)
            for (int c = 0; c < m; c++) {
                double t = B[k * m + c];
                B[k * m + c] = B[piv[k] * m + c];
                B[piv[k] * m + c] = t;
            }
    for (int k = 0; k < 6; k++)
        for (int i = k + 1; i < 6; i++) {
            const double f = A[i * 6 + k];
            for (int c = 0; c < m; c++) B[i * m + c] -= f * B[k * m + c];
        }
    for (int i = 5; i >= 0; i--) {
        for (int k = i + 1; k < 6; k++) {
            const double f = A[i * 6 + k];
            for (int c = 0; c < m; c++) B[i * m + c] -= f * B[k * m + c];
        }
        for (int c = 0; c < m; c++) B[i * m + c] *= inv[i];
    }
}

/* The reduction at the iterate q (qm its midpoint), from the tape: each element's Y, Z, W, M^-1, the reduced
   blocks and their block LU */
static int spatial_factor(int N, const double *q, const double *qm, const double *mass, const Strain *tape,
                          const Strain *end, Elem *E) {
    for (int e = 0; e < N; e++) {
        double X[9], Xi[9], M[9], Ym[9];
        frame(q, e, X);
        frame(qm, e, M);
        if (!inv3(X, Xi) || !inv3(M, E[e].Minv)) return 0;
        for (int i = 0; i < 3; i++)
            for (int k = 0; k < 3; k++) {
                E[e].Y[3 * i + k] = Xi[3 * k + i];
                Ym[3 * i + k] = E[e].Minv[3 * k + i];
            }
        tangent(E[e].Y, E[e].Z);
        tangent(Ym, E[e].W);
        memset(E[e].A, 0, 4 * 36 * sizeof(double)); /* A, Bl, Cu, X */
    }
    /* the Hessians between directors, by element (H[9e]: within e; H[9(N + j)]: elements j-1 and j) */
    double *H = calloc(18 * (size_t)N, sizeof(double));
    if (!H) return 0;
    for (int e = 0; e < N; e++) { /* the mass: a node's as it is, the directors' m_a W_a^T Z_a */
        add_node_hessian(E, 4 * e, 4 * e, mass[QB * e]);
        for (int a = 0; a < 3; a++) H[9 * e + 4 * a] += mass[QB * e + 3 + 3 * a];
    }
    for (const Strain *st = tape; st < end; st++) {
        Grad r[4];
        int nr = 0;
        for (int i = 0; i < st->n; i++) { /* projected, the same reduced block summed */
            Grad p;
            project(E, &st->g[i], &p);
            int k = 0;
            while (k < nr && r[k].b != p.b) k++;
            if (k == nr) r[nr++] = p;
            else
                for (int c = 0; c < 3; c++) {
                    r[k].gm[c] += p.gm[c];
                    r[k].g1[c] += p.g1[c];
                }
        }
        for (int i = 0; i < nr; i++) {
            const double a0 = st->stiff * r[i].gm[0], a1 = st->stiff * r[i].gm[1], a2 = st->stiff * r[i].gm[2];
            for (int j = 0; j < nr; j++) {
                double *restrict m = rblock(E, r[i].b, r[j].b);
                const double b0 = r[j].g1[0], b1 = r[j].g1[1], b2 = r[j].g1[2];
                m[0] += a0 * b0, m[1] += a0 * b1, m[2] += a0 * b2;
                m[6] += a1 * b0, m[7] += a1 * b1, m[8] += a1 * b2;
                m[12] += a2 * b0, m[13] += a2 * b1, m[14] += a2 * b2;
            }
        }
        for (int i = 0; i < st->nh; i++) {
            int u = st->hu[i], w = st->hw[i];
            if (u % 4 == 0 || w % 4 == 0) {
                add_node_hessian(E, u, w, st->hc[i]);
                add_node_hessian(E, w, u, st->hc[i]);
                continue;
            }
            if (u / 4 > w / 4) {
                int t = u;
                u = w;
                w = t;
            }
            const int au = u % 4 - 1, aw = w % 4 - 1;
            if (u / 4 == w / 4) {
                H[9 * (u / 4) + 3 * au + aw] += st->hc[i];
                H[9 * (u / 4) + 3 * aw + au] += st->hc[i];
            } else
                H[9 * (N + w / 4) + 3 * au + aw] += st->hc[i];
        }
    }
    for (int e = 0; e < N; e++) {
        weigh(E[e].W, H + 9 * e, 0, E[e].Z, E[e].A + 21);
        if (e) {
            weigh(E[e - 1].W, H + 9 * (N + e), 0, E[e].Z, E[e - 1].Cu + 21);
            weigh(E[e].W, H + 9 * (N + e), 1, E[e - 1].Z, E[e].Bl + 21);
        }
    }
    free(H);
    for (int e = 0; e < N; e++) { /* block LU: A_e -= Bl_e X_{e-1}, X_e = A_e^-1 Cu_e */
        double *A = E[e].A;
        if (e)
            for (int i = 0; i < 6; i++)
                for (int c = 0; c < 6; c++) {
                    double v = 0.0;
                    for (int m = 0; m < 6; m++) v += E[e].Bl[i * 6 + m] * E[e - 1].X[m * 6 + c];
                    A[i * 6 + c] -= v;
                }
        if (!lu6(A, E[e].piv, E[e].inv)) return 0;
        if (e < N - 1) {
            memcpy(E[e].X, E[e].Cu, sizeof E[e].X);
            lu6_solve(A, E[e].piv, E[e].inv, E[e].X, 6);
        }
    }
    return 1;
}

/* (dq, dl) = J^-1 (F, g) with the factors of spatial_factor; work: 18N */
static void spatial_solve(int N, const double *mass, const Strain *tape, const Strain *end, const Elem *E,
                          const double *F, const double *g, double *dq, double *dl, double *work) {
    const int n = QB * N;
    double *b = work, *y = work + n;
    for (int e = 0; e < N; e++) { /* the constraints' part: dD = 1/2 Y C, the node still */
        const double *ge = g + 6 * e, *Y = E[e].Y;
        const double C[9] = {ge[0], ge[3], ge[4], ge[3], ge[1], ge[5], ge[4], ge[5], ge[2]};
        double *d = dq + QB * e;
        for (int i = 0; i < 3; i++) d[i] = 0.0;
        for (int a = 0; a < 3; a++)
            for (int i = 0; i < 3; i++)
                d[3 + 3 * a + i] = 0.5 * (Y[3 * i] * C[a] + Y[3 * i + 1] * C[3 + a] + Y[3 * i + 2] * C[6 + a]);
    }
    jmul(n, mass, tape, end, dq, b);
    for (int i = 0; i < n; i++) b[i] = F[i] - b[i];
    for (int e = 0; e < N; e++) { /* the reduced right-hand side, then forward */
        double *ye = y + 6 * e;
        const double *be = b + QB * e;
        for (int i = 0; i < 3; i++) {
            double v = 0.0;
            for (int m = 0; m < 9; m++) v += E[e].W[m * 3 + i] * be[3 + m];
            ye[i] = be[i];
            ye[3 + i] = v;
        }
        if (e)
            for (int i = 0; i < 6; i++)
                for (int m = 0; m < 6; m++) ye[i] -= E[e].Bl[i * 6 + m] * y[6 * (e - 1) + m];
        lu6_solve(E[e].A, E[e].piv, E[e].inv, ye, 1);
    }
    for (int e = N - 2; e >= 0; e--) /* back */
        for (int i = 0; i < 6; i++)
            for (int m = 0; m < 6; m++) y[6 * e + i] -= E[e].X[i * 6 + m] * y[6 * (e + 1) + m];
    for (int e = 0; e < N; e++) {
        double *d = dq + QB * e;
        const double *u = y + 6 * e, *Z = E[e].Z;
        for (int i = 0; i < 3; i++) d[i] = u[i];
        for (int m = 0; m < 9; m++) d[3 + m] += Z[m * 3] * u[3] + Z[m * 3 + 1] * u[4] + Z[m * 3 + 2] * u[5];
    }
    jmul(n, mass, tape, end, dq, b);
    for (int e = 0; e < N; e++) { /* the multipliers: L = M^-1 (F - J dq) on the directors */
        double Rm[9], L[9];
        const double *Mi = E[e].Minv;
        for (int a = 0; a < 3; a++)
            for (int i = 0; i < 3; i++) Rm[3 * i + a] = F[QB * e + 3 + 3 * a + i] - b[QB * e + 3 + 3 * a + i];
        for (int a = 0; a < 3; a++)
            for (int c = 0; c < 3; c++) L[3 * a + c] = Mi[3 * a] * Rm[c] + Mi[3 * a + 1] * Rm[3 + c] + Mi[3 * a + 2] * Rm[6 + c];
        for (int p = 0; p < 6; p++) {
            const int a = PAIRS[p][0], c = PAIRS[p][1];
            dl[6 * e + p] = a == c ? 0.5 * L[4 * a] : 0.5 * (L[3 * a + c] + L[3 * c + a]);
        }
    }
}

/* numpy's order (nodes 1..N, then each element's directors) to blocks, and back */
static void to_blocks(int N, const double *in, double *out) {
    for (int e = 0; e < N; e++) {
        memcpy(out + QB * e, in + 3 * e, 3 * sizeof(double));
        memcpy(out + QB * e + 3, in + 3 * N + 9 * e, 9 * sizeof(double));
    }
}

static void from_blocks(int N, const double *in, double *out) {
    for (int e = 0; e < N; e++) {
        memcpy(out + 3 * e, in + QB * e, 3 * sizeof(double));
        memcpy(out + 3 * N + 9 * e, in + QB * e + 3, 9 * sizeof(double));
    }
}

static double spatial_size(int N, const double *dq, const double *dl, const double *scale) {
    double m = 0.0;
    for (int e = 0; e < N; e++) {
        for (int i = 0; i < QB; i++) m = fmax(m, fabs(dq[QB * e + i]) / (i < 3 ? scale[0] : 1.0));
        for (int p = 0; p < 6; p++) m = fmax(m, fabs(dl[6 * e + p]) / scale[1]);
    }
    return m;
}

static void rotation(const double *w, double *Q) { /* exp([w]x), row major: Rodrigues' formula */
    const double t2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2], t = sqrt(t2);
    const double a = t < 1e-4 ? 1 - t2 / 6 : sin(t) / t, b = t < 1e-4 ? 0.5 - t2 / 24 : (1 - cos(t)) / t2;
    const double K[9] = {0, -w[2], w[1], w[2], 0, -w[0], -w[1], w[0], 0};
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            Q[3 * i + j] = (i == j) + a * K[3 * i + j] + b * (K[3 * i] * K[j] + K[3 * i + 1] * K[3 + j] + K[3 * i + 2] * K[6 + j]);
}

static void nearest_rotation(double *X) { /* the polar factor, by X <- (X + X^-T)/2 */
    for (int it = 0; it < 50; it++) {
        double Xi[9], change = 0.0;
        if (!inv3(X, Xi)) return;
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                double v = 0.5 * (X[3 * i + j] + Xi[3 * j + i]);
                change = fmax(change, fabs(v - X[3 * i + j]));
                X[3 * i + j] = v;
            }
        if (change < 1e-15) return;
    }
}

PyDoc_STRVAR(step_spatial_doc,
"step_spatial(q0, v0, a0, lam, dt, retardation, constants, joint, mass, loads, kappa0, scale, tols, max_iter,\n"
"q1, v1) -> iterations\n\n"
"SpatialRod.step from q0, v0 (12N float64, SpatialRod.pack's order) and the directors' accelerations a0 (9N, the\n"
"same order): the first guess (`_predict`), Newton on\n"
"the step's equations from the multipliers lam (6N, overwritten by the solution's), and the velocities;\n"
"constants = (N, ds, S1, S2, S3, B1, B2, B3), joint N, mass and loads 12N (SpatialRod._mass, _loads), kappa0 3\n"
"(the drive's reference curvature, element frame), scale = (L, SpatialRod.multiplier_scale) (the update's\n"
"units for the positions and the multipliers), tols = (tol, SIMPLIFIED_TOL) (damped_newton's, with reuse). Writes\n"
"q1, v1 (12N) and returns the iterations taken, or -1 past max_iter (or at a singular Jacobian), q1, v1 and\n"
"lam then unspecified.");

static PyObject *py_step_spatial(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[10];
    Spatial s;
    double dt, retardation, tol, simplified_tol, scale[2];
    int max_iter;
    if (!PyArg_ParseTuple(args, "OOOOdd(iddddddd)OOOO(dd)(dd)iOO", &o[0], &o[1], &o[9], &o[2], &dt, &retardation, &s.N, &s.h,
                          &s.S[0], &s.S[1], &s.S[2], &s.B[0], &s.B[1], &s.B[2], &o[3], &o[4], &o[5], &o[6], &scale[0], &scale[1], &tol, &simplified_tol,
                          &max_iter, &o[7], &o[8]))
        return NULL;
    if (s.N < 1 || s.N > 1000 || !(s.h > 0) || !(dt > 0) || !(scale[0] > 0) || !(scale[1] > 0)) {
        PyErr_SetString(PyExc_ValueError, "constants: N in [1, 1000] and ds > 0; dt > 0; scale > 0");
        return NULL;
    }
    const int N = s.N, n = QB * N;
    Buf b[10];
    memset(b, 0, sizeof b);
    static const char *names[10] = {"q0", "v0", "lam", "joint", "mass", "loads", "kappa0", "q1", "v1", "a0"};
    const Py_ssize_t sizes[10] = {n, n, 6 * N, N, n, n, 3, n, n, 9 * N};
    int ok = 1;
    for (int i = 0; i < 10 && ok; i++) ok = take(o[i], &b[i], sizes[i], "d", i == 2 || i == 7 || i == 8, names[i]);
    PyObject *result = NULL;
    double *work = ok ? malloc(sizeof(double) * (14 * (size_t)n + 36 * (size_t)N)) : NULL; /* the arrays below */
    Elem *E = ok ? malloc(sizeof(Elem) * (size_t)N) : NULL;
    Strain *tape = ok ? malloc(sizeof(Strain) * 12 * (size_t)N) : NULL, *end = tape;
    if (ok && (!work || !E || !tape)) {
        PyErr_NoMemory();
        ok = 0;
    }
    if (ok) {
        const double *v0 = b[1].b.buf, *mass_in = b[4].b.buf, *loads_in = b[5].b.buf, *kappa0 = b[6].b.buf;
        double *lam = b[2].b.buf, *q_out = b[7].b.buf, *v_out = b[8].b.buf;
        double *q0 = work, *x = q0 + n, *dx = x + n, *trial = dx + n, *F = trial + n,
               *qm = F + n, *solve_work = qm + n, *mass = solve_work + 2 * n, *target = mass + n, *loads = target + n,
               *vb = loads + n, *tmp = vb + n, *g = tmp + 2 * n, *dl = g + 6 * N, *lam_trial = dl + 6 * N,
               *eps0 = lam_trial + 6 * N, *base = eps0 + 6 * N, *stiff = base + 6 * N;
        int it = 0, done = 0;
        Py_BEGIN_ALLOW_THREADS
        to_blocks(N, b[0].b.buf, q0);
        to_blocks(N, v0, vb);
        to_blocks(N, mass_in, tmp);
        to_blocks(N, loads_in, loads);
        const double k_rate = retardation / dt;
        s.a = 0.5 + k_rate;
        s.q0 = q0;
        s.joint = b[3].b.buf;
        s.mass = mass;
        s.target = target;
        s.loads = loads;
        s.base = base;
        s.stiff = stiff;
        for (int i = 0; i < n; i++) {
            mass[i] = 2.0 / (dt * dt) * tmp[i];
            target[i] = q0[i] + dt * vb[i];
        }
        for (int e = 0; e < N; e++)
            for (int k = 0; k < 3; k++) {
                stiff[3 * e + k] = s.h * s.S[k];
                stiff[3 * N + 3 * e + k] = s.joint[e] * s.B[k];
            }
        /* what q0 gives the step: the stresses' part (1/2 - tau/dt) eps0 - kappa0, from the strains at q0 */
        for (int i = 0; i < 6 * N; i++) base[i] = 0.0;
        spatial_equations(&s, q0, lam, NULL, NULL, NULL, eps0, qm);
        for (int i = 0; i < 6 * N; i++)
            base[i] = stiff[i] * ((0.5 - k_rate) * eps0[i] - (i >= 3 * N ? kappa0[i % 3] : 0.0));
        /* the first guess (`_predict`): each frame turned at its mid-step rate (v0 + dt/2 a0) over dt, the nodes
           re-chained with the strains kept, each frame made a rotation again */
        double node[3] = {0.0, 0.0, 0.0};
        for (int e = 0; e < N; e++) {
            double X0[9], V[9], Q[9], X[9], local[3];
            const double *acc = (const double *)b[9].b.buf + 9 * e; /* director a at 3a */
            frame(q0, e, X0);
            frame(vb, e, V);
            for (int i = 0; i < 3; i++)
                for (int a = 0; a < 3; a++) V[3 * i + a] += 0.5 * dt * acc[3 * a + i];
            double W[9]; /* X0^T V */
            for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++) W[3 * i + j] = X0[i] * V[j] + X0[3 + i] * V[3 + j] + X0[6 + i] * V[6 + j];
            const double w[3] = {0.5 * dt * (W[7] - W[5]), 0.5 * dt * (W[2] - W[6]), 0.5 * dt * (W[3] - W[1])};
            rotation(w, Q);
            for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++) X[3 * i + j] = X0[3 * i] * Q[j] + X0[3 * i + 1] * Q[3 + j] + X0[3 * i + 2] * Q[6 + j];
            const double *P = q0 + QB * e, *p = e ? q0 + QB * (e - 1) : ZERO3;
            for (int a = 0; a < 3; a++)
                local[a] = X0[a] * (P[0] - p[0]) + X0[3 + a] * (P[1] - p[1]) + X0[6 + a] * (P[2] - p[2]);
            for (int i = 0; i < 3; i++) {
                node[i] += X[3 * i] * local[0] + X[3 * i + 1] * local[1] + X[3 * i + 2] * local[2];
                x[QB * e + i] = node[i];
            }
            nearest_rotation(X);
            for (int i = 0; i < 3; i++)
                for (int a = 0; a < 3; a++) x[QB * e + 3 + 3 * a + i] = X[3 * i + a];
        }
        for (it = 1; it <= max_iter && !done; it++) {
            end = spatial_equations(&s, x, lam, F, g, tape, NULL, qm);
            if (!spatial_factor(N, x, qm, mass, tape, end, E)) break;
            spatial_solve(N, mass, tape, end, E, F, g, dx, dl, solve_work);
            double size = spatial_size(N, dx, dl, scale);
            if (size < tol || size < 1e-2) { /* converged, or the quadratic regime: the full step */
                for (int i = 0; i < n; i++) x[i] -= dx[i];
                for (int i = 0; i < 6 * N; i++) lam[i] -= dl[i];
                done = size < tol;
                if (!done) { /* and one correction with the same Jacobian, kept if it contracts */
                    spatial_equations(&s, x, lam, F, g, NULL, NULL, qm);
                    spatial_solve(N, mass, tape, end, E, F, g, dx, dl, solve_work);
                    const double simplified = spatial_size(N, dx, dl, scale);
                    if (simplified < size) {
                        for (int i = 0; i < n; i++) x[i] -= dx[i];
                        for (int i = 0; i < 6 * N; i++) lam[i] -= dl[i];
                    }
                    done = simplified < simplified_tol * tol;
                }
                continue;
            }
            for (double t = 1.0; t > 1e-3; t /= 2) {
                for (int i = 0; i < n; i++) trial[i] = x[i] - t * dx[i];
                for (int i = 0; i < 6 * N; i++) lam_trial[i] = lam[i] - t * dl[i];
                spatial_equations(&s, trial, lam_trial, F, g, NULL, NULL, qm);
                spatial_solve(N, mass, tape, end, E, F, g, tmp, tmp + n, solve_work);
                if (spatial_size(N, tmp, tmp + n, scale) <= (1 - t / 4) * size) break;
            }
            memcpy(x, trial, sizeof(double) * n);
            memcpy(lam, lam_trial, sizeof(double) * 6 * N);
        }
        for (int i = 0; i < n; i++) /* the velocities; d3 has no inertia, only its rate */
            tmp[i] = (i % QB) >= 9 ? (x[i] - q0[i]) / dt : 2.0 / dt * (x[i] - q0[i]) - vb[i];
        from_blocks(N, x, q_out);
        from_blocks(N, tmp, v_out);
        Py_END_ALLOW_THREADS
        result = PyLong_FromLong(done ? it - 1 : -1);
    }
    free(work);
    free(E);
    free(tape);
    for (int i = 0; i < 10; i++)
        if (b[i].held) PyBuffer_Release(&b[i].b);
    return result;
}

PyDoc_STRVAR(strains_spatial_doc,
"strains_spatial(q, constants, joint, eps)\n\n"
"SpatialRod.strains' elastic part at q (12N, SpatialRod.pack's order): the stretch and shear of each element,\n"
"then the bending and twist at each joint, into eps (6N); constants and joint as step_spatial's.");

static PyObject *py_strains_spatial(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[3];
    Spatial s;
    if (!PyArg_ParseTuple(args, "O(iddddddd)OO", &o[0], &s.N, &s.h, &s.S[0], &s.S[1], &s.S[2], &s.B[0], &s.B[1],
                          &s.B[2], &o[1], &o[2]))
        return NULL;
    if (s.N < 1 || s.N > 1000 || !(s.h > 0)) {
        PyErr_SetString(PyExc_ValueError, "constants: N in [1, 1000] and ds > 0");
        return NULL;
    }
    const int N = s.N, n = QB * N;
    Buf b[3];
    memset(b, 0, sizeof b);
    static const char *names[3] = {"q", "joint", "eps"};
    const Py_ssize_t sizes[3] = {n, N, 6 * N};
    int ok = 1;
    for (int i = 0; i < 3 && ok; i++) ok = take(o[i], &b[i], sizes[i], "d", i == 2, names[i]);
    double *q = ok ? malloc(sizeof(double) * 2 * (size_t)n) : NULL; /* and the (unused) midpoint */
    if (ok && !q) {
        PyErr_NoMemory();
        ok = 0;
    }
    if (ok) {
        s.joint = b[1].b.buf;
        to_blocks(N, b[0].b.buf, q);
        spatial_equations(&s, q, NULL, NULL, NULL, NULL, b[2].b.buf, q + n);
    }
    free(q);
    for (int i = 0; i < 3; i++)
        if (b[i].held) PyBuffer_Release(&b[i].b);
    return ok ? Py_NewRef(Py_None) : NULL;
}

static PyMethodDef methods[] = {{"step", py_step, METH_VARARGS, step_doc},
                                {"step_spatial", py_step_spatial, METH_VARARGS, step_spatial_doc},
                                {"strains_spatial", py_strains_spatial, METH_VARARGS, strains_spatial_doc},
                                {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_dynkernel",
                                    "The dynamic rods' time steps, compiled (backend_sim/rod_dynamics.py, rod_dynamics_3d.py).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__dynkernel(void) { return PyModule_Create(&module); }
