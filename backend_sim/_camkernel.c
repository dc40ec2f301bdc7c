/* The camera's ray casting and wall shading (backend_sim/camera.py `Camera._trace` and `Camera._wall`),
compiled: the same steps, 64 rays at a time, in loops over the block that the compiler vectorizes.

camera.py turns the frame into tables first, in the camera frame: one row per branch (its cone, the sphere
at its division, its texture frame) and the stages a ray may pass through (which cones and spheres each
holds, and its exits: a ray that leaves through branch c's tube beyond or before a threshold goes on into
another stage, starting where it left). Here every ray walks those stages, then the wall it ends on is
shaded: depth, what it met, the mucosa's albedo (texture, bilinear and wrapped, and the cartilage rings),
the light it gets from the lens and the cosine of incidence; a wall at a time, so that the branch's row
is a constant of the loop. `capsules` intersects the forceps; `compose` puts each ray's colour at its
pixel. The exposure and the lens's blur stay in camera.py.
*/
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "_buffers.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

/* fmax/fmin are library calls that handle NaN; none reaches these */
#define MAX(a, b) ((a) > (b) ? (a) : (b))
#define MIN(a, b) ((a) < (b) ? (a) : (b))

enum { OPEN = 0, CONE = 1, SPHERE = 2, OUTSIDE = 3 };
enum { ROW = 24, MAX_STAGES_PER_RAY = 64 }; /* a ray's stages: a bound, should the tables ever loop */
/* a branch row: a(3) u(3) h0 k r0 length C kk | centre(3) c.c - r^2 | e1(3) e2(3) s_start ringed */

#define MAX_SHAPES 8 /* a stage's cones and spheres */
#define BLOCK 64      /* rays traced together: the loops over them are what the compiler vectorizes */

/* With GCC or Clang on x86-64 the ray walk is built twice: for SSE2 (4 floats to a vector, every
   x86-64 has it) and for AVX2 with FMA (8), which runs where the processor has those. */
#ifndef HAVE_WIDE /* -DHAVE_WIDE=0 builds SSE2 alone */
#if (defined(__GNUC__) || defined(__clang__)) && defined(__x86_64__)
#define HAVE_WIDE 1
#else
#define HAVE_WIDE 0
#endif
#endif
#if defined(__GNUC__) /* the walk and its helpers, inlined into each build (GCC will not by itself across targets) */
#define INTO_WALK static inline __attribute__((always_inline))
#else
#define INTO_WALK static inline
#endif

typedef struct { /* a stage's shapes: cones first, then spheres */
    int n, mc, ids[MAX_SHAPES];
    float ux[MAX_SHAPES], uy[MAX_SHAPES], uz[MAX_SHAPES], ax[MAX_SHAPES], ay[MAX_SHAPES], az[MAX_SHAPES],
        h0[MAX_SHAPES], q[MAX_SHAPES], C[MAX_SHAPES], len[MAX_SHAPES], kk[MAX_SHAPES], cx[MAX_SHAPES],
        cy[MAX_SHAPES], cz[MAX_SHAPES], cc[MAX_SHAPES];
} Stage;

typedef struct { /* the rays of a block waiting at one stage: their index in the block and start depth */
    int m, idx[BLOCK];
    float t0[BLOCK];
} Queue;

typedef struct {
    const double *rows;
    const Stage *stages;
    const int32_t *exit_off, *exits; /* exits: (branch, below, stage) */
    const double *thresholds;
    const float *texture;
    int tex_n;
    float inv_texel, ring_k, membranous;
} Scene;


static void fill_stage(Stage *st, const double *rows, const int32_t *cones, int mc, const int32_t *spheres, int ms) {
    memset(st, 0, sizeof *st);
    st->n = mc + ms;
    st->mc = mc;
    for (int j = 0; j < st->n; j++) {
        const double *r = rows + ROW * (j < mc ? cones[j] : spheres[j - mc]);
        st->ids[j] = j < mc ? cones[j] : spheres[j - mc];
        st->ux[j] = (float)r[3]; st->uy[j] = (float)r[4]; st->uz[j] = (float)r[5];
        st->ax[j] = (float)r[0]; st->ay[j] = (float)r[1]; st->az[j] = (float)r[2];
        st->h0[j] = (float)r[6]; st->q[j] = (float)(r[11] * r[6] + r[7] * r[8]);
        st->C[j] = (float)r[10]; st->len[j] = (float)r[9]; st->kk[j] = (float)r[11];
        st->cx[j] = (float)r[12]; st->cy[j] = (float)r[13]; st->cz[j] = (float)r[14]; st->cc[j] = (float)r[15];
    }
}

/* Entry and exit depths of m rays (dx, dy, dz) with cone j of a stage (camera.py `_stage`), and d.u */
INTO_WALK void cone_span(const Stage *st, int j, int m, const float *restrict dx, const float *restrict dy,
                         const float *restrict dz, float *restrict t_in, float *restrict t_out, float *restrict dus) {
    const float ux = st->ux[j], uy = st->uy[j], uz = st->uz[j], ax = st->ax[j], ay = st->ay[j], az = st->az[j];
    const float q = st->q[j], C = st->C[j], kk = st->kk[j], h0 = st->h0[j], len = st->len[j];
    for (int i = 0; i < m; i++) {
        float du = dx[i] * ux + dy[i] * uy + dz[i] * uz, dw = -(dx[i] * ax + dy[i] * ay + dz[i] * az);
        float A = MAX(1.0f - kk * du * du, 1e-6f), B = dw - du * q, disc = B * B - A * C;
        float root = sqrtf(MAX(disc, 0.0f)), inv_a = 1.0f / A;
        float inv_du = 1.0f / (fabsf(du) < 1e-7f ? 1e-7f : du);
        float s0 = -h0 * inv_du, s1 = (len - h0) * inv_du;
        t_in[i] = disc <= 0 ? INFINITY : MAX((-B - root) * inv_a, MIN(s0, s1));
        t_out[i] = MIN((-B + root) * inv_a, MAX(s0, s1));
        dus[i] = du;
    }
}

INTO_WALK void sphere_span(const Stage *st, int j, int m, const float *restrict dx, const float *restrict dy,
                           const float *restrict dz, float *restrict t_in, float *restrict t_out) {
    const float cx = st->cx[j], cy = st->cy[j], cz = st->cz[j], cc = st->cc[j];
    for (int i = 0; i < m; i++) {
        float dc = dx[i] * cx + dy[i] * cy + dz[i] * cz, disc = dc * dc - cc, root = sqrtf(MAX(disc, 0.0f));
        t_in[i] = disc > 0 ? dc - root : INFINITY;
        t_out[i] = dc + root;
    }
}

/* The texture (n x n texels of 4 floats: B, G, R and padding) at texel (x, y), bilinear, wrapped; x along
   the airway (columns), y around it (rows) */
INTO_WALK void texel(const Scene *sc, float x, float y, float *restrict out) {
    const int n = sc->tex_n;
    const float fn = (float)n, inv_n = 1.0f / fn;
    float wx = x - fn * floorf(x * inv_n), wy = y - fn * floorf(y * inv_n); /* in [0, n] */
    int ix = (int)wx, iy = (int)wy;
    float ax = wx - (float)ix, ay = wy - (float)iy;
    ix = ix >= n ? ix - n : ix;
    iy = iy >= n ? iy - n : iy;
    int ix1 = ix + 1 == n ? 0 : ix + 1, iy1 = iy + 1 == n ? 0 : iy + 1;
    const float *p00 = sc->texture + 4 * (iy * n + ix), *p01 = sc->texture + 4 * (iy * n + ix1);
    const float *p10 = sc->texture + 4 * (iy1 * n + ix), *p11 = sc->texture + 4 * (iy1 * n + ix1);
    const float w00 = (1 - ay) * (1 - ax), w01 = (1 - ay) * ax, w10 = ay * (1 - ax), w11 = ay * ax;
    for (int c = 0; c < 4; c++) out[c] = w00 * p00[c] + w01 * p01[c] + w10 * p10[c] + w11 * p11[c];
}

/* |atan2(y, x)| in [0, pi], within 2e-4 rad (a polynomial in min/max): the wall's angle from the
   posterior line, mirrored at the anterior one. Branch-free, so that the loops below vectorize. */
INTO_WALK float abs_atan2(float y, float x) {
    float ax = fabsf(x), ay = fabsf(y), mx = MAX(ax, ay), mn = MIN(ax, ay);
    float a = mn / MAX(mx, 1e-30f), q = a * a;
    float r = ((-0.0464964749f * q + 0.15931422f) * q - 0.327622764f) * q * a + a;
    r = ay > ax ? 1.57079637f - r : r;
    return x < 0 ? 3.14159274f - r : r;
}

/* cos(2 pi f) for any f, within 2.5e-5: reduced to a quarter turn, then a Taylor polynomial */
INTO_WALK float cos_turns(float f) {
    f = fabsf(f - floorf(f) - 0.5f); /* cos(2 pi f) = -cos(2 pi (f - 1/2)), |f - 1/2| in [0, 1/2] */
    float g = f > 0.25f ? 0.5f - f : f, sign = f > 0.25f ? 1.0f : -1.0f; /* cos(pi - x) = -cos(x) */
    float x = 6.28318548f * g, x2 = x * x;
    return sign * (1 + x2 * (-0.5f + x2 * (1.0f / 24 + x2 * (-1.0f / 720 + x2 * (1.0f / 40320)))));
}

/* The wall m rays end on, all on one branch's cone (or all on its division's sphere) (camera.py `_wall`):
   r is the branch's row (as float). Writes the albedo (m x 3), the light from the lens per unit of
   exposure, and cos(incidence). */
INTO_WALK void shade_span(const Scene *sc, const float *restrict r, int cone, int m, const float *restrict dx,
                          const float *restrict dy, const float *restrict dz, const float *restrict t,
                          float *restrict albedo, float *restrict irradiance, float *restrict cos_inc) {
    float tx[BLOCK], ty[BLOCK], keep[BLOCK], add[BLOCK];
    const float turns = sc->ring_k / 6.28318548f, ax = r[0], ay = r[1], az = r[2], ux = r[3], uy = r[4], uz = r[5];
    const float cx = cone ? ax : r[12], cy = cone ? ay : r[13], cz = cone ? az : r[14], radial_h = cone ? 1.0f : 0.0f;
    const float rings = r[23], scale = r[8] * sc->inv_texel;
    for (int i = 0; i < m; i++) {
        float px = dx[i] * t[i], py = dy[i] * t[i], pz = dz[i] * t[i];
        float rx = px - ax, ry = py - ay, rz = pz - az, h = rx * ux + ry * uy + rz * uz;
        /* from the axis (cone) or the centre (sphere) to the hit */
        float qx = px - cx - radial_h * h * ux, qy = py - cy - radial_h * h * uy, qz = pz - cz - radial_h * h * uz;
        float c = MAX(qx * dx[i] + qy * dy[i] + qz * dz[i], 0.0f) / MAX(sqrtf(qx * qx + qy * qy + qz * qz), 1e-6f);
        float depth = MAX(t[i], 1.0f);
        cos_inc[i] = c;
        irradiance[i] = c * dz[i] / (depth * depth);
        float phi = abs_atan2(rx * r[19] + ry * r[20] + rz * r[21], rx * r[16] + ry * r[17] + rz * r[18]);
        float s_mm = r[22] + h;
        tx[i] = s_mm * sc->inv_texel;
        ty[i] = phi * scale;
        float ringed = rings * MIN(MAX((phi - sc->membranous) / 0.35f + 0.5f, 0.0f), 1.0f);
        float ring = 0.5f + 0.5f * cos_turns(turns * s_mm);
        keep[i] = 1 - 0.3f * ringed * (1 - ring);
        add[i] = 0.12f * ringed * ring;
    }
    for (int i = 0; i < m; i++) {
        float a[4];
        texel(sc, tx[i], ty[i], a);
        for (int c = 0; c < 3; c++) albedo[3 * i + c] = a[c] * keep[i] + add[i];
    }
}

/* Every ray of rays (3 x P) through the stages, then the wall it ends on shaded (see trace below) */
INTO_WALK void walk(const Scene *scp, const Stage *stages, Queue *queues, const float *rows_f, Py_ssize_t S,
                    Py_ssize_t P, const float *rays, float *t_out, int8_t *kind, float *albedo, float *irr,
                    float *cosi) {
    const Scene sc = *scp;
    for (Py_ssize_t i0 = 0; i0 < P; i0 += BLOCK) {
        int n = (int)(P - i0 < BLOCK ? P - i0 : BLOCK), pending = 1;
        for (Py_ssize_t s = 0; s < S; s++) queues[s].m = 0;
        for (int i = 0; i < n; i++) {
            queues[0].idx[i] = i;
            queues[0].t0[i] = 0.0f;
        }
        queues[0].m = n;
        int shape_of[BLOCK], hops[BLOCK] = {0};
        while (pending) { /* stages form a tree: every ray ends after a few */
            pending = 0;
            for (Py_ssize_t s = 0; s < S; s++) {
                Queue *qu = queues + s;
                int m = qu->m;
                if (!m) continue;
                qu->m = 0;
                const Stage *st = stages + s;
                float dx[BLOCK], dy[BLOCK], dz[BLOCK], t_in[MAX_SHAPES][BLOCK], t_ex[MAX_SHAPES][BLOCK],
                    dus[MAX_SHAPES][BLOCK], t0[BLOCK];
                int idx[BLOCK];
                memcpy(idx, qu->idx, sizeof(int) * m);
                memcpy(t0, qu->t0, sizeof(float) * m);
                for (int i = 0; i < m; i++) {
                    Py_ssize_t r = i0 + idx[i];
                    dx[i] = rays[r];
                    dy[i] = rays[P + r];
                    dz[i] = rays[2 * P + r];
                }
                for (int j = 0; j < st->mc; j++) cone_span(st, j, m, dx, dy, dz, t_in[j], t_ex[j], dus[j]);
                for (int j = st->mc; j < st->n; j++) sphere_span(st, j, m, dx, dy, dz, t_in[j], t_ex[j]);
                for (int i = 0; i < m; i++) { /* where the ray leaves the union for good */
                    float t = t0[i], further = -INFINITY;
                    for (int it = 0; it < 16; it++) {
                        float f = -INFINITY;
                        for (int j = 0; j < st->n; j++)
                            if (t_in[j][i] <= t + 1e-4f && t_ex[j][i] > f) f = t_ex[j][i];
                        further = f;
                        if (!(further > t)) break;
                        t = MAX(t, further);
                    }
                    int w = 0; /* the first shape that reaches that far, as numpy's argmax picks */
                    for (int j = 0; j < st->n; j++)
                        if (t_in[j][i] <= t + 1e-4f && t_ex[j][i] == further) {
                            w = j;
                            break;
                        }
                    int k = w < st->mc ? CONE : SPHERE, shape = st->ids[w], next = -1;
                    float h_end = 0.0f;
                    if (k == CONE) {
                        h_end = st->h0[w] + t * dus[w][i];
                        if (h_end >= st->len[w] - 1e-3f || h_end <= 1e-3f) k = OPEN;
                    }
                    if (s == 0 && further <= 0.0f) k = OUTSIDE;
                    if (k <= CONE)
                        for (int e = sc.exit_off[s]; e < sc.exit_off[s + 1]; e++) {
                            const int32_t *x = sc.exits + 3 * e;
                            if (x[0] == shape && (x[1] ? h_end < sc.thresholds[e] : h_end > sc.thresholds[e])) {
                                next = x[2];
                                break;
                            }
                        }
                    if (next >= 0 && ++hops[idx[i]] < MAX_STAGES_PER_RAY) { /* on, from where it left */
                        Queue *to = queues + next;
                        to->idx[to->m] = idx[i];
                        to->t0[to->m++] = t * 0.9999f - 1e-4f;
                        pending = 1;
                    } else {
                        Py_ssize_t r = i0 + idx[i];
                        t_out[r] = t;
                        kind[r] = (int8_t)k;
                        shape_of[idx[i]] = shape;
                    }
                }
            }
        }
        /* the walls, shaded a wall at a time: rays of a block mostly end on one or two */
        int todo[BLOCK], nt = 0;
        for (int i = 0; i < n; i++) {
            Py_ssize_t r = i0 + i;
            if (kind[r] == CONE || kind[r] == SPHERE) todo[nt++] = i;
            else albedo[3 * r] = albedo[3 * r + 1] = albedo[3 * r + 2] = irr[r] = cosi[r] = 0.0f;
        }
        while (nt) {
            int shape = shape_of[todo[0]], k = kind[i0 + todo[0]], same[BLOCK], ns = 0, rest = 0;
            float sx[BLOCK], sy[BLOCK], sz[BLOCK], st_[BLOCK], s_alb[3 * BLOCK], s_irr[BLOCK], s_cos[BLOCK];
            for (int j = 0; j < nt; j++) {
                int i = todo[j];
                Py_ssize_t r = i0 + i;
                if (shape_of[i] == shape && kind[r] == k) {
                    sx[ns] = rays[r];
                    sy[ns] = rays[P + r];
                    sz[ns] = rays[2 * P + r];
                    st_[ns] = t_out[r];
                    same[ns++] = i;
                } else {
                    todo[rest++] = i;
                }
            }
            nt = rest;
            shade_span(&sc, rows_f + ROW * shape, k == CONE, ns, sx, sy, sz, st_, s_alb, s_irr, s_cos);
            for (int j = 0; j < ns; j++) {
                Py_ssize_t r = i0 + same[j];
                memcpy(albedo + 3 * r, s_alb + 3 * j, 3 * sizeof(float));
                irr[r] = s_irr[j];
                cosi[r] = s_cos[j];
            }
        }
    }
}

#define WALK_ARGS const Scene *sc, const Stage *stages, Queue *queues, const float *rows_f, Py_ssize_t S, \
    Py_ssize_t P, const float *rays, float *t_out, int8_t *kind, float *albedo, float *irr, float *cosi
#define WALK_PASS sc, stages, queues, rows_f, S, P, rays, t_out, kind, albedo, irr, cosi
static void walk_plain(WALK_ARGS) { walk(WALK_PASS); }
#if HAVE_WIDE
__attribute__((target("avx2,fma"))) static void walk_wide(WALK_ARGS) { walk(WALK_PASS); }
static int wide_runs(void) { return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"); }
#else
static void walk_wide(WALK_ARGS) { walk(WALK_PASS); }
static int wide_runs(void) { return 0; }
#endif

PyDoc_STRVAR(trace_doc,
"trace(rays, rows, cone_off, cones, sphere_off, spheres, exit_off, exits, thresholds, texture, inv_texel, ring_k,\n"
"      membranous, t, kind, albedo, irradiance, cos_inc, wide=True)\n\n"
"Every ray (rays: 3 x P float32, camera frame) through the stages from stage 0 at the lens, then the wall it\n"
"ends on shaded with the texture (n x n x 4 float32: B, G, R, padding).\n"
"Writes t (P float32), kind (P int8: OPEN, CONE, SPHERE, OUTSIDE), and for CONE and SPHERE\n"
"albedo (P x 3 float32 BGR), irradiance and cos_inc (P float32); other rays get zeros there.\n"
"wide: the AVX2 build where the processor has it (WIDE); False, the SSE2 build.");

static PyObject *py_trace(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[18];
    double inv_texel, ring_k, membranous;
    int wide = 1;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOdddOOOOO|p", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &o[7], &o[8],
                          &o[9], &inv_texel, &ring_k, &membranous, &o[13], &o[14], &o[15], &o[16], &o[17], &wide))
        return NULL;
    Buf b[18];
    memset(b, 0, sizeof b);
    PyObject *result = NULL;
    int ok = take(o[0], &b[0], -1, "f", 0, "rays");
    Py_ssize_t P = ok ? b[0].b.len / 4 / 3 : 0;
    if (ok && b[0].b.len != 12 * P) {
        PyErr_SetString(PyExc_ValueError, "rays: expected 3 x P float32");
        ok = 0;
    }
    ok = ok && take(o[1], &b[1], -1, "d", 0, "rows");
    Py_ssize_t NB = ok ? b[1].b.len / 8 / ROW : 0;
    ok = ok && take(o[2], &b[2], -1, "i", 0, "cone_off");
    Py_ssize_t S = ok ? b[2].b.len / 4 - 1 : 0;
    if (ok && (S < 1 || b[1].b.len != 8 * ROW * NB)) {
        PyErr_SetString(PyExc_ValueError, "rows: expected NB x 24 float64, and at least one stage");
        ok = 0;
    }
    ok = ok && take(o[3], &b[3], -1, "i", 0, "cones") && take(o[4], &b[4], S + 1, "i", 0, "sphere_off") &&
         take(o[5], &b[5], -1, "i", 0, "spheres") && take(o[6], &b[6], S + 1, "i", 0, "exit_off") &&
         take(o[7], &b[7], -1, "i", 0, "exits") && take(o[8], &b[8], -1, "d", 0, "thresholds") &&
         take(o[9], &b[9], -1, "f", 0, "texture") && take(o[13], &b[13], P, "f", 1, "t") &&
         take(o[14], &b[14], P, "b", 1, "kind") && take(o[15], &b[15], 3 * P, "f", 1, "albedo") &&
         take(o[16], &b[16], P, "f", 1, "irradiance") && take(o[17], &b[17], P, "f", 1, "cos_inc");
    if (ok) { /* every index the walk follows must lie inside its table */
        const int32_t *co = b[2].b.buf, *so = b[4].b.buf, *eo = b[6].b.buf, *cones = b[3].b.buf, *sph = b[5].b.buf,
                      *ex = b[7].b.buf;
        Py_ssize_t nc = b[3].b.len / 4, ns = b[5].b.len / 4, ne = b[7].b.len / 12, nt = b[8].b.len / 8;
        Py_ssize_t tex = b[9].b.len / 4, tn = (Py_ssize_t)floor(sqrt((double)tex / 4) + 0.5);
        ok = co[0] == 0 && so[0] == 0 && eo[0] == 0 && co[S] == nc && so[S] == ns && eo[S] == ne && ne == nt &&
             4 * tn * tn == tex && b[7].b.len == 12 * ne;
        for (Py_ssize_t s = 0; ok && s < S; s++)
            ok = co[s] <= co[s + 1] && so[s] <= so[s + 1] && eo[s] <= eo[s + 1] &&
                 (co[s + 1] - co[s]) + (so[s + 1] - so[s]) <= MAX_SHAPES && co[s + 1] > co[s];
        for (Py_ssize_t i = 0; ok && i < nc; i++) ok = cones[i] >= 0 && cones[i] < NB;
        for (Py_ssize_t i = 0; ok && i < ns; i++) ok = sph[i] >= 0 && sph[i] < NB;
        for (Py_ssize_t i = 0; ok && i < ne; i++) ok = ex[3 * i] >= 0 && ex[3 * i] < NB && ex[3 * i + 2] >= 0 && ex[3 * i + 2] < S;
        if (!ok) PyErr_SetString(PyExc_ValueError, "stage tables: an offset or index out of range (or a stage "
                                                   "without cones, or over 8 shapes)");
    }
    Stage *stages = NULL;
    Queue *queues = NULL;
    float *rows_f = NULL;
    if (ok && (!(stages = malloc(sizeof(Stage) * S)) || !(queues = malloc(sizeof(Queue) * S)) ||
               !(rows_f = malloc(sizeof(float) * ROW * NB)))) {
        PyErr_NoMemory();
        ok = 0;
    }
    if (ok) {
        const int32_t *co = b[2].b.buf, *so = b[4].b.buf;
        for (Py_ssize_t i = 0; i < ROW * NB; i++) rows_f[i] = (float)((const double *)b[1].b.buf)[i];
        for (Py_ssize_t s = 0; s < S; s++)
            fill_stage(stages + s, b[1].b.buf, (const int32_t *)b[3].b.buf + co[s], co[s + 1] - co[s],
                       (const int32_t *)b[5].b.buf + so[s], so[s + 1] - so[s]);
        Scene sc = {b[1].b.buf, stages, b[6].b.buf, b[7].b.buf, b[8].b.buf, b[9].b.buf,
                    (int)floor(sqrt((double)(b[9].b.len / 4) / 4) + 0.5), (float)inv_texel, (float)ring_k,
                    (float)membranous};
        void (*build)(WALK_ARGS) = wide && wide_runs() ? walk_wide : walk_plain;
        Py_BEGIN_ALLOW_THREADS
        build(&sc, stages, queues, rows_f, S, P, b[0].b.buf, b[13].b.buf, b[14].b.buf, b[15].b.buf, b[16].b.buf,
              b[17].b.buf);
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
    free(stages);
    free(queues);
    free(rows_f);
    for (int i = 0; i < 18; i++)
        if (b[i].held) PyBuffer_Release(&b[i].b);
    return result;
}

/* Entry depth of m rays into the capsule from a to b of radius rad (camera.py `_capsule_entry`): t, or
   infinity where a ray misses it or enters it behind the lens */
static void capsule_entry(int m, const float *restrict dx, const float *restrict dy, const float *restrict dz,
                          const float *restrict cap, float *restrict t_best, float *restrict win, float id) {
    float t_hit[BLOCK];
    const float ax = cap[0], ay = cap[1], az = cap[2], rad = cap[6];
    float ux = cap[3] - ax, uy = cap[4] - ay, uz = cap[5] - az;
    const float length = sqrtf(ux * ux + uy * uy + uz * uz);
    ux /= length; uy /= length; uz /= length;
    const float wu = -(ax * ux + ay * uy + az * uz), ww = ax * ax + ay * ay + az * az;
    const float C = ww - wu * wu - rad * rad, bx = cap[3], by = cap[4], bz = cap[5];
    const float ca = ww - rad * rad, cb = bx * bx + by * by + bz * bz - rad * rad;
    for (int i = 0; i < m; i++) {
        float du = dx[i] * ux + dy[i] * uy + dz[i] * uz, A = MAX(1 - du * du, 1e-9f);
        float B = -(dx[i] * ax + dy[i] * ay + dz[i] * az) - du * wu, disc = B * B - A * C;
        float t = disc > 0 ? (-B - sqrtf(MAX(disc, 0.0f))) / A : INFINITY, h = wu + t * du;
        t = ((h >= 0) & (h <= length) & (t > 0)) ? t : INFINITY;
        float da = dx[i] * ax + dy[i] * ay + dz[i] * az, disc_a = da * da - ca;
        float ta = disc_a > 0 ? da - sqrtf(MAX(disc_a, 0.0f)) : INFINITY;
        t = MIN(t, ta > 0 ? ta : INFINITY);
        float db = dx[i] * bx + dy[i] * by + dz[i] * bz, disc_b = db * db - cb;
        float tb = disc_b > 0 ? db - sqrtf(MAX(disc_b, 0.0f)) : INFINITY;
        t_hit[i] = MIN(t, tb > 0 ? tb : INFINITY);
    }
    for (int i = 0; i < m; i++) {
        win[i] = t_hit[i] < t_best[i] ? id : win[i];
        t_best[i] = MIN(t_best[i], t_hit[i]);
    }
}

PyDoc_STRVAR(capsules_doc,
"capsules(rays, caps, t, normal)\n\n"
"The nearest entry of every ray (rays: 3 x P float32, from the origin) into the capsules (caps: K x 7\n"
"float32 rows a, b, radius): t (P float32, infinity where none is hit) and the outward normal there\n"
"(P x 3 float32).");

static PyObject *py_capsules(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[4];
    if (!PyArg_ParseTuple(args, "OOOO", &o[0], &o[1], &o[2], &o[3])) return NULL;
    Buf b[4];
    memset(b, 0, sizeof b);
    PyObject *result = NULL;
    int ok = take(o[0], &b[0], -1, "f", 0, "rays") && take(o[1], &b[1], -1, "f", 0, "caps");
    Py_ssize_t P = ok ? b[0].b.len / 12 : 0, K = ok ? b[1].b.len / 28 : 0;
    if (ok && (b[0].b.len != 12 * P || b[1].b.len != 28 * K || K > 8)) {
        PyErr_SetString(PyExc_ValueError, "rays: expected 3 x P float32; caps: K x 7 float32, K <= 8");
        ok = 0;
    }
    ok = ok && take(o[2], &b[2], P, "f", 1, "t") && take(o[3], &b[3], 3 * P, "f", 1, "normal");
    if (ok) {
        const float *rays = b[0].b.buf, *caps = b[1].b.buf;
        float *t = b[2].b.buf, *normal = b[3].b.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i0 = 0; i0 < P; i0 += BLOCK) {
            int m = (int)(P - i0 < BLOCK ? P - i0 : BLOCK);
            float win[BLOCK], tb[BLOCK], dx[BLOCK], dy[BLOCK], dz[BLOCK];
            for (int i = 0; i < m; i++) {
                tb[i] = INFINITY;
                win[i] = -1;
                dx[i] = rays[i0 + i];
                dy[i] = rays[P + i0 + i];
                dz[i] = rays[2 * P + i0 + i];
            }
            for (Py_ssize_t k = 0; k < K; k++) capsule_entry(m, dx, dy, dz, caps + 7 * k, tb, win, (float)k);
            memcpy(t + i0, tb, sizeof(float) * m);
            for (int i = 0; i < m; i++) { /* the normal: from the capsule's axis to the entry point */
                float *nrm = normal + 3 * (i0 + i);
                nrm[0] = nrm[1] = nrm[2] = 0;
                if (win[i] < 0) continue;
                const float *cap = caps + 7 * (int)win[i], ti = t[i0 + i];
                float d[3] = {rays[i0 + i], rays[P + i0 + i], rays[2 * P + i0 + i]}, u[3], p[3];
                for (int c = 0; c < 3; c++) {
                    u[c] = cap[3 + c] - cap[c];
                    p[c] = d[c] * ti - cap[c];
                }
                float len = sqrtf(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
                float h = MIN(MAX((p[0] * u[0] + p[1] * u[1] + p[2] * u[2]) / len, 0.0f), len);
                for (int c = 0; c < 3; c++) nrm[c] = p[c] - h * u[c] / len;
                float nn = MAX(sqrtf(nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]), 1e-9f);
                for (int c = 0; c < 3; c++) nrm[c] /= nn;
            }
        }
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
    for (int i = 0; i < 4; i++)
        if (b[i].held) PyBuffer_Release(&b[i].b);
    return result;
}

PyDoc_STRVAR(compose_doc,
"compose(bgr, pixels, image)\n\n"
"Each ray's colour (bgr: P x 3 float32) into the image (N x 3 float32, N pixels) at its pixel (pixels: P int32,\n"
"each in [0, N)).");

static PyObject *py_compose(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[3];
    if (!PyArg_ParseTuple(args, "OOO", &o[0], &o[1], &o[2])) return NULL;
    Buf b[3];
    memset(b, 0, sizeof b);
    PyObject *result = NULL;
    int ok = take(o[1], &b[1], -1, "i", 0, "pixels");
    Py_ssize_t P = ok ? b[1].b.len / 4 : 0;
    ok = ok && take(o[0], &b[0], 3 * P, "f", 0, "bgr") && take(o[2], &b[2], -1, "f", 1, "image");
    Py_ssize_t N = ok ? b[2].b.len / 12 : 0;
    if (ok && b[2].b.len != 12 * N) {
        PyErr_SetString(PyExc_ValueError, "image: expected N x 3 float32");
        ok = 0;
    }
    const int32_t *px = ok ? b[1].b.buf : NULL;
    for (Py_ssize_t i = 0; ok && i < P; i++)
        if (px[i] < 0 || px[i] >= N) {
            PyErr_Format(PyExc_ValueError, "pixels: %d is outside the image's %zd", (int)px[i], N);
            ok = 0;
        }
    if (ok) {
        const float *bgr = b[0].b.buf;
        float *img = b[2].b.buf;
        for (Py_ssize_t i = 0; i < P; i++) memcpy(img + 3 * (Py_ssize_t)px[i], bgr + 3 * i, 12);
        result = Py_None;
        Py_INCREF(result);
    }
    for (int i = 0; i < 3; i++)
        if (b[i].held) PyBuffer_Release(&b[i].b);
    return result;
}

/* Branch-free, so that the tone loop vectorizes (also on SSE2, which has no floorf instruction):
   2^x for x <= 0 within 1e-7 relative (0 below 2^-126), from the exponent's bits and a polynomial
   for the fraction fitted here (the floor from float sums: GCC vectorizes no float-to-int conversion
   of a clamped value); log2(x) for x > 0 within 1e-7 absolute, from the exponent's bits and
   atanh's series of the mantissa. */
INTO_WALK float bits_to_float(int32_t i) {
    float f;
    memcpy(&f, &i, 4);
    return f;
}

INTO_WALK int32_t float_to_bits(float f) {
    int32_t i;
    memcpy(&i, &f, 4);
    return i;
}

INTO_WALK float exp2_neg(float x) {
    const float magic = 12582912.0f; /* 1.5 * 2^23: adding it rounds to an integer, kept in the low bits */
    x = MAX(x, -126.0f);
    float r = (x + magic) - magic;
    r -= r > x ? 1.0f : 0.0f; /* the floor */
    float f = x - r; /* in [0, 1) */
    float p = 1.0f + f * (0.693147063f + f * (0.240229309f + f * (0.0554852858f + f * (0.00967544224f +
                          f * (0.00124679471f + f * 0.000216125292f)))));
    float v = bits_to_float(float_to_bits(p) + (float_to_bits(r + magic) - float_to_bits(magic)) * (1 << 23));
    return x <= -126.0f ? 0.0f : v;
}

INTO_WALK float log2_pos(float x) {
    int32_t i = float_to_bits(x);
    float e = (float)(((i >> 23) & 0xff) - 127), m = bits_to_float((i & 0x007fffff) | 0x3f800000); /* m in [1, 2) */
    float big = m > 1.41421356f ? 1.0f : 0.0f;
    m *= 1.0f - 0.5f * big; /* in [0.71, 1.41] */
    float z = (m - 1.0f) / (m + 1.0f), z2 = z * z;
    float ln = 2.0f * z * (1.0f + z2 * (1.0f / 3 + z2 * (1.0f / 5 + z2 * (1.0f / 7 + z2 * (1.0f / 9)))));
    return e + big + 1.44269504f * ln;
}

/* 1 - e^-y, from its series below y = 1/32, where the difference would lose digits */
INTO_WALK float one_minus_exp_neg(float y) {
    float series = y * (1.0f - y * (0.5f - y * (1.0f / 6 - y * (1.0f / 24))));
    float diff = 1.0f - exp2_neg(-1.44269504f * y);
    return y < 0.03125f ? series : diff;
}

/* x^p for x >= 0, p > 0 (0 stays 0: log2 of 1e-30 times p underflows the exponential) */
INTO_WALK float power(float x, float p) { return exp2_neg(p * log2_pos(MAX(x, 1e-30f))); }

/* camera.py `_tone`: (1 - e^(-albedo E))^(1/2.2) per channel, plus shine * cos^sharpness * min(1, E/2) */
INTO_WALK void tone(Py_ssize_t n, const float *restrict albedo, const float *restrict irr, const float *restrict cosi,
                    float gain, float shine, float sharpness, float *restrict out) {
    for (Py_ssize_t i = 0; i < n; i++) {
        float e = gain * irr[i], c = cosi[i], b = albedo[3 * i], g = albedo[3 * i + 1], r = albedo[3 * i + 2];
        float glint = shine * power(MIN(c, 1.0f), sharpness) * MIN(1.0f, 0.5f * e);
        out[3 * i] = power(one_minus_exp_neg(b * e), 1.0f / 2.2f) + glint;
        out[3 * i + 1] = power(one_minus_exp_neg(g * e), 1.0f / 2.2f) + glint;
        out[3 * i + 2] = power(one_minus_exp_neg(r * e), 1.0f / 2.2f) + glint;
    }
}

#if HAVE_WIDE
__attribute__((target("avx2,fma"))) static void tone_wide(Py_ssize_t n, const float *albedo, const float *irr,
                                                         const float *cosi, float gain, float shine, float sharpness,
                                                         float *out) {
    tone(n, albedo, irr, cosi, gain, shine, sharpness, out);
}
#endif

PyDoc_STRVAR(tone_doc,
"tone(albedo, irradiance, cos_inc, gain, shine, sharpness, bgr)\n\n"
"Display colours (bgr: P x 3 float32) of P rays from their albedo (P x 3 float32), irradiance and cos_inc\n"
"(P float32 each) at exposure gain: camera.py `_tone`. Only where WIDE: its SSE2 build would not vectorize\n"
"(the interleaved colours), and OpenCV's is faster than that.");

static PyObject *py_tone(PyObject *self, PyObject *args) {
    (void)self;
    PyObject *o[4];
    double gain, shine, sharpness;
    if (!PyArg_ParseTuple(args, "OOOdddO", &o[0], &o[1], &o[2], &gain, &shine, &sharpness, &o[3])) return NULL;
    if (!wide_runs()) {
        PyErr_SetString(PyExc_RuntimeError, "tone: this build or processor has no AVX2 (WIDE is 0)");
        return NULL;
    }
    Buf b[4];
    memset(b, 0, sizeof b);
    PyObject *result = NULL;
    int ok = take(o[1], &b[1], -1, "f", 0, "irradiance");
    Py_ssize_t P = ok ? b[1].b.len / 4 : 0;
    ok = ok && take(o[0], &b[0], 3 * P, "f", 0, "albedo") && take(o[2], &b[2], P, "f", 0, "cos_inc") &&
         take(o[3], &b[3], 3 * P, "f", 1, "bgr");
#if HAVE_WIDE
    if (ok) {
        Py_BEGIN_ALLOW_THREADS
        tone_wide(P, b[0].b.buf, b[1].b.buf, b[2].b.buf, (float)gain, (float)shine, (float)sharpness, b[3].b.buf);
        Py_END_ALLOW_THREADS
        result = Py_None;
        Py_INCREF(result);
    }
#endif
    for (int i = 0; i < 4; i++)
        if (b[i].held) PyBuffer_Release(&b[i].b);
    return result;
}

static PyMethodDef methods[] = {{"trace", py_trace, METH_VARARGS, trace_doc},
                                {"capsules", py_capsules, METH_VARARGS, capsules_doc},
                                {"compose", py_compose, METH_VARARGS, compose_doc},
                                {"tone", py_tone, METH_VARARGS, tone_doc},
                                {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_camkernel",
                                    "The camera's ray casting and wall shading, compiled (backend_sim/camera.py).",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__camkernel(void) {
    PyObject *m = PyModule_Create(&module);
    if (m && PyModule_AddIntConstant(m, "WIDE", wide_runs()) < 0) Py_CLEAR(m); /* 1: trace's AVX2 build runs here */
    return m;
}
