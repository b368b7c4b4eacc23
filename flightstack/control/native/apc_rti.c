/* APC's real-time iteration, compiled: one call per control period.
 *
 * The same optimal control problem and scheme as the reference implementation
 * (flightstack/control/apc_reference.py): multiple shooting on the virtual quadrotor's 17 states
 * (body and lagged rotor forces), Gauss-Newton cost, the four virtual rotor forces in their box at
 * every node, an optional cost on the change of the inputs (between nodes, and from the last
 * command), one SQP step per period from the shifted previous solution. What differs is how the
 * step's quadratic program is solved: not condensed to a dense problem, but on its stage
 * structure, by a Riccati recursion for the equality-constrained problem inside a primal-dual
 * active-set iteration on the input bounds, warm-started with the previous period's active set.
 * Without active bounds (nearly every period) that is one backward and one forward sweep.
 *
 * The input-change cost couples consecutive inputs; the recursion carries it by augmenting each
 * stage's state with the previous input's step, z_k = [dx_k; du_(k-1)] (21), whose dynamics
 * and cost have a fixed block structure that the sweeps use directly.
 *
 * Everything about the model (the RK4 step, its Jacobians, the cost's Gauss-Newton terms, the
 * frame change to the virtual quadrotor) is CasADi-generated C compiled into the same library
 * (apc_model.h): those formulas live once, in Python (flightstack.model.dynamics,
 * flightstack.model.rotations, flightstack.control.apc). This file holds only the iteration and
 * its linear algebra.
 *
 * Storage: matrices column-major, a(i, j) = a[i + LD * j] with the leading dimension padded to
 * LD = 24 rows (zeros below the last row) so that every column operation is whole SIMD vectors.
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "apc_model.h"

#define NX 17  /* state: p, q (w x y z), v, w, rotor forces */
#define NU 4   /* virtual rotor force commands */
#define NZ 21  /* a stage's state in the recursion: dx and the previous input's step */
#define LD 24  /* padded column length */
#define NXB 13 /* body state */
#define NP 43  /* model parameters (flightstack.model.dynamics.ModelParams.vector) */
#define NW 12  /* cost residuals per node: position, attitude, velocity, rates */
#define NMAX 64

#define PDAS_ITER 12    /* primal-dual active-set steps before the one-at-a-time fallback */
#define SINGLE_ITER 160 /* one-at-a-time steps before giving up */

#define ALIGN __attribute__((aligned(64)))

/* What the last call did (read in place by the caller: apc_last_stats). */
typedef struct {
    double solve_s;    /* wall time of the solve */
    int qp_iterations; /* active-set iterations */
    int qp_failed;     /* 1: the QP hit its iteration limit or failed numerically */
    int restarted;     /* 1: a non-finite iterate was redone from a fresh guess */
} apc_stats;

typedef struct {
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    const casadi_real **arg;
    casadi_real **res;
    casadi_int *iw;
    casadi_real *w;
} cg_work;

typedef struct {
    /* stage data of the step's QP, in (dx, du), padded */
    double A[NX * LD] ALIGN;   /* dx_(k+1) = A dx_k + B du_k + c */
    double B[NU * LD] ALIGN;
    double c[LD] ALIGN;
    double Q[NX * LD] ALIGN;   /* 0.5 dx' Q dx + q' dx: the node's Gauss-Newton cost */
    double q[LD] ALIGN;
    /* the recursion's terms and feedback */
    double H11[NX * LD] ALIGN; /* Q + A' P11 A: the z-Hessian's dx block */
    double hx[LD] ALIGN;       /* the z-gradient */
    double HuxT[NU * LD] ALIGN; /* Hux' (z x u) */
    double Huu[NU * NU];
    double hu[NU];
    double KT[NU * LD] ALIGN;  /* K' (z x u): du = K z + kk */
    double kk[NU];
    double P[NZ * LD] ALIGN;   /* cost-to-go of this stage's z */
    double pv[LD] ALIGN;
} stage;

typedef struct {
    /* configuration */
    int n;              /* nodes */
    double node_dt;     /* node spacing, s */
    double period;      /* control period, s: the forward prediction's step */
    double shift;       /* warm-start shift per call, a fraction of a node (<= 1) */
    double w2_node[NW]; /* residual weights, nodes 1..n-1 */
    double w2_term[NW]; /* and at the last node */
    double r_w;         /* input weight over the squared force scale */
    double r_rate;      /* input-change weight between nodes, over the squared force scale */
    double r_step;      /* the first input's change from the last command sent, likewise */
    double f_lo, f_hi;  /* virtual rotor bounds, N */
    double p[NP];       /* model parameters (disturbance included) */
    double ginv[16];    /* G_V^-1 */
    double to_virtual[16];  /* assembly wrench -> virtual rotor forces */
    double to_assembly[16]; /* virtual rotor forces -> assembly wrench */
    double frame[13];   /* q_theta (4) and R_z (9, column-major): assembly -> virtual frame */
    /* rotors pinned at known forces (failed, or a lost unit's): their wrench beyond the thrust
     * share the virtual rotors' bounds credit them with (assembly frame), taken from every
     * wrench read and added to the one returned; and its torque in the virtual frame, which
     * the disturbance torque in p includes */
    double fixed_w[4];
    double fixed_tv[3];
    /* the iterate (warm start) */
    double xs[(NMAX + 1) * NX];
    double us[NMAX * NU];
    signed char act[NMAX * NU]; /* -1 at the lower bound, +1 at the upper, 0 free */
    int warm;
    double last_f[NU];  /* the last solve's first forces: the rotors' believed state without an
                           actuator model, and the input-change cost's "last command" */
    /* the step's QP */
    stage st[NMAX + 1];
    double lo[NMAX * NU], hi[NMAX * NU], rg[NMAX * NU], rate[NMAX * NU];
    double z[(NMAX + 1) * LD] ALIGN;
    double du[NMAX * NU], grad[NMAX * NU];
    double refs[(NMAX + 1) * NXB];
    double u_target[NU];
    /* generated functions' work */
    cg_work node, term, step, guess, virt;
    apc_stats stats;    /* of the last call */
} apc_ws;

/* ---------------------------------------------------------------- generated-code plumbing */

static int cg_alloc(cg_work *cw, int (*work)(casadi_int *, casadi_int *, casadi_int *,
                                             casadi_int *))
{
    work(&cw->sz_arg, &cw->sz_res, &cw->sz_iw, &cw->sz_w);
    cw->arg = calloc((size_t)cw->sz_arg + 1, sizeof(casadi_real *));
    cw->res = calloc((size_t)cw->sz_res + 1, sizeof(casadi_real *));
    cw->iw = calloc((size_t)cw->sz_iw + 1, sizeof(casadi_int));
    cw->w = calloc((size_t)cw->sz_w + 1, sizeof(casadi_real));
    return cw->arg && cw->res && cw->iw && cw->w;
}

static void cg_free(cg_work *cw)
{
    free((void *)cw->arg);
    free(cw->res);
    free(cw->iw);
    free(cw->w);
}

static double now_s(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

/* ---------------------------------------------------------------- column kernels (LD rows) */

static inline void col_zero(double *restrict y)
{
    for (int i = 0; i < LD; i++) y[i] = 0.0;
}

static inline void col_axpy(double *restrict y, const double *restrict x, double a)
{
    for (int i = 0; i < LD; i++) y[i] += a * x[i];
}

static inline double col_dot(const double *restrict x, const double *restrict y, int n)
{
    double s = 0.0;
    for (int i = 0; i < n; i++) s += x[i] * y[i];
    return s;
}

/* y (LD x ncol) = y0 + a (LD x k) * b (k x ncol, leading dimension ldb), skipping zeros of b;
 * y0 = NULL: zero. The column is accumulated in registers. */
static inline void mm_cols(double *restrict y, const double *restrict y0,
                           const double *restrict a, int k, const double *restrict b, int ldb,
                           int ncol)
{
    for (int j = 0; j < ncol; j++) {
        double acc[LD];
        if (y0)
            for (int i = 0; i < LD; i++) acc[i] = y0[i + LD * j];
        else
            for (int i = 0; i < LD; i++) acc[i] = 0.0;
        for (int l = 0; l < k; l++) {
            const double blj = b[l + ldb * j];
            if (blj == 0.0) continue;
            const double *al = a + LD * l;
            for (int i = 0; i < LD; i++) acc[i] += al[i] * blj;
        }
        for (int i = 0; i < LD; i++) y[i + LD * j] = acc[i];
    }
}

/* Cholesky of the symmetric positive definite m (n x n, n <= NU) in place (lower); 0 if not
 * positive definite */
static int chol(double *m, int n)
{
    for (int j = 0; j < n; j++) {
        double d = m[j + n * j];
        for (int l = 0; l < j; l++) d -= m[j + n * l] * m[j + n * l];
        if (!(d > 0.0)) return 0;
        d = sqrt(d);
        m[j + n * j] = d;
        for (int i = j + 1; i < n; i++) {
            double s = m[i + n * j];
            for (int l = 0; l < j; l++) s -= m[i + n * l] * m[j + n * l];
            m[i + n * j] = s / d;
        }
    }
    return 1;
}

/* solve (L L') x = b in place, L from chol */
static void chol_solve(const double *l, double *b, int n)
{
    for (int i = 0; i < n; i++) {
        double s = b[i];
        for (int k = 0; k < i; k++) s -= l[i + n * k] * b[k];
        b[i] = s / l[i + n * i];
    }
    for (int i = n - 1; i >= 0; i--) {
        double s = b[i];
        for (int k = i + 1; k < n; k++) s -= l[k + n * i] * b[k];
        b[i] = s / l[i + n * i];
    }
}

/* ---------------------------------------------------------------- the QP on its stages */

/* Stage k's terms that depend on the next stage's cost-to-go only:
 *   z = [dx; du_prev], z+ = [A dx + B du + c; du],
 *   Huu = B'P11B + B'P12 + P21B + P22 + (r_w + r_k) I  (r_k: r_step at k = 0, else r_rate)
 *   Hux = [B'P11A + P21A, -r_rate I],  hu = B'(P11 c + pv1) + P21 c + pv2 + rg
 *   Hxx = [[Q + A'P11A, 0], [0, r_rate I]],  hx = [q + A'(P11 c + pv1); -rate] */
static void stage_terms(apc_ws *ws, int k)
{
    stage *s = &ws->st[k];
    const stage *nx = &ws->st[k + 1];
    const double *p = nx->P;
    double pa[NX * LD] ALIGN, pb[NU * LD] ALIGN, pc[LD] ALIGN, t[NU * LD] ALIGN;
    mm_cols(pa, NULL, p, NX, s->A, LD, NX);  /* rows 0..16: P11 A, rows 17..20: P21 A */
    mm_cols(pb, NULL, p, NX, s->B, LD, NU);  /* P11 B; P21 B */
    mm_cols(pc, nx->pv, p, NX, s->c, LD, 1);
    const double r_rate = k > 0 ? ws->r_rate : 0.0;
    /* Huu */
    for (int j = 0; j < NU; j++)
        for (int i = 0; i < NU; i++)
            s->Huu[i + NU * j] = col_dot(s->B + LD * i, pb + LD * j, NX) + pb[NX + i + LD * j]
                                 + pb[NX + j + LD * i] + p[NX + i + LD * (NX + j)];
    const double r_k = k > 0 ? ws->r_rate : ws->r_step;
    for (int i = 0; i < NU; i++) s->Huu[i + NU * i] += ws->r_w + r_k;
    /* Hux' = [A'(P11 B + P12); -r_rate I]: t = P11 B + P12 */
    for (int j = 0; j < NU; j++) {
        for (int i = 0; i < LD; i++) t[i + LD * j] = i < NX ? pb[i + LD * j] + p[i + LD * (NX + j)]
                                                            : 0.0;
    }
    for (int j = 0; j < NU; j++) {
        double *hj = s->HuxT + LD * j;
        for (int i = 0; i < NX; i++) hj[i] = col_dot(s->A + LD * i, t + LD * j, LD);
        for (int i = NX; i < LD; i++) hj[i] = 0.0;
    }
    for (int j = 0; j < NU; j++) s->HuxT[NX + j + LD * j] = -r_rate;
    /* hu */
    for (int i = 0; i < NU; i++)
        s->hu[i] = col_dot(s->B + LD * i, pc, NX) + pc[NX + i] + ws->rg[NU * k + i];
    if (k == 0) return; /* z_0 = 0: no cost-to-go in z */
    /* H11 = Q + A' (P11 A) (symmetric: one triangle computed), hx = q + A' (P11 c + pv1) */
    for (int j = 0; j < NX; j++) {
        const double *paj = pa + LD * j;
        for (int i = 0; i <= j; i++) {
            const double v = s->Q[i + LD * j] + col_dot(s->A + LD * i, paj, LD);
            s->H11[i + LD * j] = v;
            s->H11[j + LD * i] = v;
        }
        for (int i = NX; i < LD; i++) s->H11[i + LD * j] = 0.0;
    }
    for (int i = 0; i < NX; i++) s->hx[i] = s->q[i] + col_dot(s->A + LD * i, pc, LD);
    for (int i = NX; i < LD; i++) s->hx[i] = 0.0;
    for (int i = 0; i < NU; i++) s->hx[NX + i] = -ws->rate[NU * k + i];
}

/* Stage k's feedback for its active set, and (k > 0) its cost-to-go P_k, pv_k. 0 on a
 * numerical failure. */
static int stage_feedback(apc_ws *ws, int k)
{
    stage *s = &ws->st[k];
    const signed char *act = ws->act + NU * k;
    int free_idx[NU], nf = 0;
    double ubar[NU];
    for (int i = 0; i < NU; i++) {
        if (act[i] == 0) {
            free_idx[nf++] = i;
            ubar[i] = 0.0;
        } else {
            ubar[i] = act[i] < 0 ? ws->lo[NU * k + i] : ws->hi[NU * k + i];
        }
    }
    for (int i = 0; i < NU * LD; i++) s->KT[i] = 0.0;
    for (int i = 0; i < NU; i++) s->kk[i] = ubar[i];
    if (nf > 0) {
        double m[NU * NU], rhs[NU], minv[NU * NU];
        for (int a = 0; a < nf; a++) {
            const int ia = free_idx[a];
            for (int b = 0; b < nf; b++) m[a + nf * b] = s->Huu[ia + NU * free_idx[b]];
            double v = s->hu[ia];
            for (int j = 0; j < NU; j++)
                if (act[j] != 0) v += s->Huu[ia + NU * j] * ubar[j];
            rhs[a] = v;
        }
        if (!chol(m, nf)) return 0;
        chol_solve(m, rhs, nf);
        for (int a = 0; a < nf; a++) s->kk[free_idx[a]] = -rhs[a];
        if (k > 0) {
            for (int b = 0; b < nf; b++) {
                double e[NU] = {0.0};
                e[b] = 1.0;
                chol_solve(m, e, nf);
                for (int a = 0; a < nf; a++) minv[a + nf * b] = e[a];
            }
            /* K_f' = -Hux_f' Minv */
            for (int a = 0; a < nf; a++) {
                double *kt = s->KT + LD * free_idx[a];
                for (int b = 0; b < nf; b++)
                    col_axpy(kt, s->HuxT + LD * free_idx[b], -minv[b + nf * a]);
            }
        }
    }
    if (k == 0) return 1;
    /* P_k = Hxx + Hux' K (= Hxx - Hux_f' Huu_ff^-1 Hux_f, symmetric to rounding), pv_k = hx + Hux' kk */
    double *pk = s->P;
    for (int j = 0; j < NZ; j++) {
        double *pj = pk + LD * j;
        if (j < NX) {
            for (int i = 0; i < LD; i++) pj[i] = s->H11[i + LD * j];
        } else {
            col_zero(pj);
            pj[j] = ws->r_rate;
        }
        for (int a = 0; a < nf; a++) {
            const int i = free_idx[a];
            const double kij = s->KT[j + LD * i];
            if (kij != 0.0) col_axpy(pj, s->HuxT + LD * i, kij);
        }
    }
    for (int i = 0; i < LD; i++) s->pv[i] = s->hx[i];
    for (int i = 0; i < NU; i++)
        if (s->kk[i] != 0.0) col_axpy(s->pv, s->HuxT + LD * i, s->kk[i]);
    return 1;
}

/* Backward sweep: stage `top` gets only its feedback (its terms are current) unless `full`,
 * the stages below it everything. */
static int backward(apc_ws *ws, int top, int full)
{
    for (int k = top; k >= 0; k--) {
        if (k < top || full) stage_terms(ws, k);
        if (!stage_feedback(ws, k)) return 0;
    }
    return 1;
}

/* Forward sweep from z_0 = 0: inputs, states and the cost's gradient in every input. */
static void forward(apc_ws *ws)
{
    const int n = ws->n;
    col_zero(ws->z);
    for (int k = 0; k < n; k++) {
        const stage *s = &ws->st[k];
        const double *z = ws->z + LD * k;
        double *u = ws->du + NU * k, *zn = ws->z + LD * (k + 1), *g = ws->grad + NU * k;
        for (int i = 0; i < NU; i++) u[i] = col_dot(s->KT + LD * i, z, NZ) + s->kk[i];
        for (int i = 0; i < LD; i++) zn[i] = s->c[i];
        for (int l = 0; l < NX; l++)
            if (z[l] != 0.0) col_axpy(zn, s->A + LD * l, z[l]);
        for (int i = 0; i < NU; i++)
            if (u[i] != 0.0) col_axpy(zn, s->B + LD * i, u[i]);
        for (int i = 0; i < NU; i++) zn[NX + i] = u[i];
        for (int i = 0; i < NU; i++) {
            double v = col_dot(s->HuxT + LD * i, z, NZ) + s->hu[i];
            for (int j = 0; j < NU; j++) v += s->Huu[i + NU * j] * u[j];
            g[i] = v;
        }
    }
}

/* One active-set update; returns the highest stage whose set changed (-1: optimal). With
 * `single`, only the most violated condition changes. */
static int update_active(apc_ws *ws, int single)
{
    const int m = NU * ws->n;
    int top = -1, worst = -1;
    double worst_v = 0.0;
    for (int j = 0; j < m; j++) {
        const double tol_x = 1e-10 * (1.0 + ws->hi[j] - ws->lo[j]), tol_g = 1e-9;
        double viol = 0.0;
        signed char to = ws->act[j];
        if (ws->act[j] == 0) {
            if (ws->du[j] < ws->lo[j] - tol_x) {
                viol = ws->lo[j] - ws->du[j];
                to = -1;
            } else if (ws->du[j] > ws->hi[j] + tol_x) {
                viol = ws->du[j] - ws->hi[j];
                to = 1;
            }
        } else if (ws->act[j] < 0 && ws->grad[j] < -tol_g) {
            viol = -ws->grad[j];
            to = 0;
        } else if (ws->act[j] > 0 && ws->grad[j] > tol_g) {
            viol = ws->grad[j];
            to = 0;
        }
        if (to == ws->act[j]) continue;
        if (single) {
            if (viol > worst_v) {
                worst_v = viol;
                worst = j;
            }
        } else {
            ws->act[j] = to;
            top = j / NU;
        }
    }
    if (single && worst >= 0) {
        const int j = worst;
        ws->act[j] = ws->act[j] != 0 ? 0 : (ws->du[j] < ws->lo[j] ? -1 : 1);
        top = j / NU;
    }
    return top;
}

/* Solve the step's QP; 1 when optimal, 0 when the iteration limit or a numerical failure hit
 * (the last iterate, clipped to the bounds, is kept then). */
static int solve_qp(apc_ws *ws)
{
    const int n = ws->n;
    stage *last = &ws->st[n];
    for (int i = 0; i < NZ * LD; i++) last->P[i] = 0.0;
    for (int j = 0; j < NX; j++)
        for (int i = 0; i < LD; i++) last->P[i + LD * j] = last->Q[i + LD * j];
    for (int i = 0; i < LD; i++) last->pv[i] = last->q[i];
    int top = n - 1, full = 1;
    ws->stats.qp_iterations = 0;
    for (int it = 0; it < PDAS_ITER + SINGLE_ITER; it++) {
        if (!backward(ws, top, full)) {
            /* the free inputs' Hessian is positive definite for r_w > 0: only a non-finite
             * linearisation gets here; retry with every input free */
            memset(ws->act, 0, (size_t)(NU * n));
            if (!backward(ws, n - 1, 1)) return 0;
        }
        full = 0;
        forward(ws);
        ws->stats.qp_iterations = it + 1;
        top = update_active(ws, it >= PDAS_ITER);
        if (top < 0) return 1;
    }
    for (int j = 0; j < NU * n; j++) {
        if (ws->du[j] < ws->lo[j]) ws->du[j] = ws->lo[j];
        if (ws->du[j] > ws->hi[j]) ws->du[j] = ws->hi[j];
    }
    return 0;
}

/* ---------------------------------------------------------------- the iteration */

static void normalise_quaternion(double *q)
{
    const double s = 1.0 / sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int i = 0; i < 4; i++) q[i] *= s;
}

static double clip(double v, double lo, double hi)
{
    return v < lo ? lo : (v > hi ? hi : v);
}

static void mv4(const double *a, const double *x, double *y)
{
    for (int i = 0; i < 4; i++)
        y[i] = a[i] * x[0] + a[i + 4] * x[1] + a[i + 8] * x[2] + a[i + 12] * x[3];
}

/* Forces that hold a level hover against the disturbance: the input cost's target. */
static void steady_forces(apc_ws *ws)
{
    const double *p = ws->p;
    const double wrench[4] = {p[0] * p[35] + p[39], -p[40], -p[41], -p[42]};
    mv4(ws->ginv, wrench, ws->u_target);
    for (int i = 0; i < NU; i++) ws->u_target[i] = clip(ws->u_target[i], ws->f_lo, ws->f_hi);
}

static void initial_guess(apc_ws *ws, const double *x0)
{
    const int n = ws->n;
    const double hover = clip(ws->p[0] * ws->p[35] / 4.0, ws->f_lo, ws->f_hi);
    for (int j = 0; j < NU * n; j++) ws->us[j] = hover;
    memcpy(ws->xs, x0, sizeof(double) * NX);
    cg_work *g = &ws->guess;
    for (int k = 0; k < n; k++) {
        g->arg[0] = ws->xs + NX * k;
        g->arg[1] = ws->us + NU * k;
        g->arg[2] = ws->p;
        g->res[0] = ws->xs + NX * (k + 1);
        apc_guess(g->arg, g->res, g->iw, g->w, 0);
    }
    memset(ws->act, 0, sizeof ws->act);
}

static void linearise(apc_ws *ws)
{
    const int n = ws->n;
    double xn[LD] ALIGN;
    cg_work *g = &ws->node;
    for (int k = 0; k < n; k++) {
        stage *s = &ws->st[k];
        g->arg[0] = ws->xs + NX * k;
        g->arg[1] = ws->us + NU * k;
        g->arg[2] = ws->refs + NXB * k;
        g->arg[3] = ws->p;
        g->arg[4] = ws->w2_node;
        g->res[0] = xn;
        g->res[1] = s->A;
        g->res[2] = s->B;
        g->res[3] = s->Q; /* node 0's state is the measurement: its cost terms go unused */
        g->res[4] = s->q;
        apc_node(g->arg, g->res, g->iw, g->w, 0);
        for (int i = 0; i < LD; i++) s->c[i] = i < NX ? xn[i] - ws->xs[NX * (k + 1) + i] : 0.0;
        const double *u_prev = k > 0 ? ws->us + NU * (k - 1) : ws->last_f;
        const double r_k = k > 0 ? ws->r_rate : ws->r_step;
        for (int i = 0; i < NU; i++) {
            const int j = NU * k + i;
            ws->rate[j] = r_k * (ws->us[j] - u_prev[i]);
            ws->rg[j] = ws->r_w * (ws->us[j] - ws->u_target[i]) + ws->rate[j];
            ws->lo[j] = ws->f_lo - ws->us[j];
            ws->hi[j] = ws->f_hi - ws->us[j];
        }
    }
    stage *s = &ws->st[n];
    g = &ws->term;
    g->arg[0] = ws->xs + NX * n;
    g->arg[1] = ws->refs + NXB * n;
    g->arg[2] = ws->w2_term;
    g->res[0] = s->Q;
    g->res[1] = s->q;
    apc_terminal(g->arg, g->res, g->iw, g->w, 0);
}

/* One RTI step from x0 (17) with node references ws->refs (13 per node, virtual frame). */
static int rti(apc_ws *ws, const double *x0)
{
    const int n = ws->n;
    if (!ws->warm) {
        initial_guess(ws, x0);
        ws->warm = 1;
    } else {
        const double f = ws->shift;
        for (int k = 0; k < n; k++)
            for (int i = 0; i < NX; i++)
                ws->xs[NX * k + i] += f * (ws->xs[NX * (k + 1) + i] - ws->xs[NX * k + i]);
        for (int k = 0; k + 1 < n; k++)
            for (int i = 0; i < NU; i++)
                ws->us[NU * k + i] += f * (ws->us[NU * (k + 1) + i] - ws->us[NU * k + i]);
    }
    const double *q0 = ws->xs + 3;
    if (q0[0] * x0[3] + q0[1] * x0[4] + q0[2] * x0[5] + q0[3] * x0[6] < 0)
        for (int k = 0; k <= n; k++)
            for (int i = 3; i < 7; i++) ws->xs[NX * k + i] = -ws->xs[NX * k + i];
    memcpy(ws->xs, x0, sizeof(double) * NX);
    steady_forces(ws);
    linearise(ws);
    ws->stats.qp_failed = !solve_qp(ws);
    for (int j = 0; j < NU * n; j++) ws->us[j] += ws->du[j];
    for (int k = 1; k <= n; k++) {
        for (int i = 0; i < NX; i++) ws->xs[NX * k + i] += ws->z[LD * k + i];
        normalise_quaternion(ws->xs + NX * k + 3);
    }
    for (int j = 0; j < NX * (n + 1); j++)
        if (!isfinite(ws->xs[j])) return 0;
    for (int j = 0; j < NU * n; j++)
        if (!isfinite(ws->us[j])) return 0;
    return 1;
}

/* ---------------------------------------------------------------- the public interface */

apc_ws *apc_create(int n)
{
    if (n < 1 || n > NMAX) return NULL;
    apc_ws *ws = aligned_alloc(64, (sizeof(apc_ws) + 63) / 64 * 64);
    if (!ws) return NULL;
    memset(ws, 0, sizeof(apc_ws));
    ws->n = n;
    if (!(cg_alloc(&ws->node, apc_node_work) && cg_alloc(&ws->term, apc_terminal_work)
          && cg_alloc(&ws->step, apc_step_work) && cg_alloc(&ws->guess, apc_guess_work)
          && cg_alloc(&ws->virt, apc_to_virtual_work))) {
        free(ws);
        return NULL;
    }
    return ws;
}

void apc_destroy(apc_ws *ws)
{
    if (!ws) return;
    cg_free(&ws->node);
    cg_free(&ws->term);
    cg_free(&ws->step);
    cg_free(&ws->guess);
    cg_free(&ws->virt);
    free(ws);
}

/* Weights (squared, per residual), timing and bounds. */
void apc_configure(apc_ws *ws, double node_dt, double period, const double *w2_node,
                   const double *w2_term, double r_w, double r_rate, double r_step, double f_lo,
                   double f_hi)
{
    ws->node_dt = node_dt;
    ws->period = period;
    ws->shift = node_dt > 0 ? fmin(1.0, period / node_dt) : 1.0;
    memcpy(ws->w2_node, w2_node, sizeof ws->w2_node);
    memcpy(ws->w2_term, w2_term, sizeof ws->w2_term);
    ws->r_w = r_w;
    ws->r_rate = r_rate;
    ws->r_step = r_step;
    ws->f_lo = f_lo;
    ws->f_hi = f_hi;
}

/* The maps between the assembly and the virtual quadrotor: G_V^-1, the wrench maps (all
 * column-major 4 x 4) and the frame (q_theta, R_z column-major). */
void apc_set_frames(apc_ws *ws, const double *ginv, const double *to_virtual,
                    const double *to_assembly, const double *frame)
{
    memcpy(ws->ginv, ginv, sizeof ws->ginv);
    memcpy(ws->to_virtual, to_virtual, sizeof ws->to_virtual);
    memcpy(ws->to_assembly, to_assembly, sizeof ws->to_assembly);
    memcpy(ws->frame, frame, sizeof ws->frame);
}

double *apc_params(apc_ws *ws) { return ws->p; }
double *apc_fixed_wrench(apc_ws *ws) { return ws->fixed_w; }
double *apc_fixed_torque(apc_ws *ws) { return ws->fixed_tv; }
double *apc_xs(apc_ws *ws) { return ws->xs; }
double *apc_us(apc_ws *ws) { return ws->us; }
double *apc_last_forces(apc_ws *ws) { return ws->last_f; }
double *apc_refs(apc_ws *ws) { return ws->refs; }
void apc_reset(apc_ws *ws) { ws->warm = 0; }
void apc_set_warm(apc_ws *ws) { ws->warm = 1; }
apc_stats *apc_last_stats(apc_ws *ws) { return &ws->stats; }

/* One RTI step from x0 (17) on the node references already in apc_refs (virtual frame, 13 per
 * node); u0 gets the first node's virtual rotor forces. 1 when finite (a non-finite iterate is
 * redone once from a fresh hover guess; should that fail too, the hover forces are returned and
 * the result is 0). */
int apc_solve(apc_ws *ws, const double *x0, double *u0)
{
    const double t0 = now_s();
    int ok = rti(ws, x0);
    ws->stats.restarted = 0;
    if (!ok) {
        ws->stats.restarted = 1;
        ws->warm = 0;
        ok = rti(ws, x0);
    }
    if (ok) {
        memcpy(u0, ws->us, sizeof(double) * NU);
    } else {
        ws->warm = 0;
        steady_forces(ws);
        memcpy(u0, ws->u_target, sizeof(double) * NU);
    }
    memcpy(ws->last_f, u0, sizeof(double) * NU);
    ws->stats.solve_s = now_s() - t0;
    return ok;
}

/* The whole controller step at time t: the assembly state x (13) to the virtual frame, the
 * rotors believed at w_now (assembly wrench; NULL: the last solve's forces), forward-predicted
 * over the `npend` commands still on their way (assembly wrenches, oldest first), the reference
 * table (`ntab` rows of 13, spacing tab_dt) sampled at the nodes, one RTI step. wrench gets the
 * first node's wrench in the assembly frame (the pinned rotors' included), u0 its virtual rotor
 * forces. Returns apc_solve's result. */
int apc_control(apc_ws *ws, double t, const double *x, const double *w_now,
                const double *pending, int npend, const double *table, int ntab, double tab_dt,
                double *wrench, double *u0)
{
    double x0[NX], xp[NX], fv[NU], wv[4];
    cg_work *v = &ws->virt;
    v->arg[0] = x;
    v->arg[1] = ws->frame;
    v->res[0] = x0;
    apc_to_virtual(v->arg, v->res, v->iw, v->w, 0);
    if (w_now) {
        for (int i = 0; i < 4; i++) wv[i] = w_now[i] - ws->fixed_w[i];
        mv4(ws->to_virtual, wv, x0 + NXB);
    } else {
        memcpy(x0 + NXB, ws->last_f, sizeof(double) * NU);
    }
    cg_work *s = &ws->step;
    for (int j = 0; j < npend; j++) {
        for (int i = 0; i < 4; i++) wv[i] = pending[4 * j + i] - ws->fixed_w[i];
        mv4(ws->to_virtual, wv, fv);
        s->arg[0] = x0;
        s->arg[1] = fv;
        s->arg[2] = ws->p;
        s->res[0] = xp;
        apc_step(s->arg, s->res, s->iw, s->w, 0);
        memcpy(x0, xp, sizeof x0);
        t += ws->period;
    }
    const double last = (double)(ntab - 1);
    for (int k = 0; k <= ws->n; k++) {
        const double pos = clip((t + k * ws->node_dt) / tab_dt, 0.0, last);
        int i = (int)pos;
        if (i > ntab - 2) i = ntab - 2;
        if (i < 0) i = 0;
        const int i1 = ntab > 1 ? i + 1 : i;
        const double f = ntab > 1 ? pos - i : 0.0;
        const double *a = table + NXB * i, *b = table + NXB * i1;
        double ref[NXB];
        for (int j = 0; j < NXB; j++) ref[j] = a[j] * (1.0 - f) + b[j] * f;
        normalise_quaternion(ref + 3);
        v->arg[0] = ref;
        v->res[0] = ws->refs + NXB * k;
        apc_to_virtual(v->arg, v->res, v->iw, v->w, 0);
    }
    const int ok = apc_solve(ws, x0, u0);
    mv4(ws->to_assembly, u0, wrench);
    for (int i = 0; i < 4; i++) wrench[i] += ws->fixed_w[i];
    return ok;
}

/* ---------------------------------------------------------------- the step's QP as data */

/* The active set the next step starts from (-1 lower bound, +1 upper, 0 free; n x NU). */
signed char *apc_active(apc_ws *ws) { return ws->act; }

/* The QP the last step solved, unpadded and row-major, to hold it against other solvers
 * (`mars bench apc`): a (n, NX, NX), b (n, NX, NU), c (n, NX) the linearised dynamics;
 * qm (n+1, NX, NX), qv (n+1, NX) the nodes' Gauss-Newton cost (node 0's unused: dx_0 = 0);
 * rg, rate, lo, hi (n, NU) the inputs' gradient, their change's gradient and bounds; du (n, NU)
 * the solution. */
void apc_qp_export(const apc_ws *ws, double *a, double *b, double *c, double *qm, double *qv,
                   double *rg, double *rate, double *lo, double *hi, double *du)
{
    const int n = ws->n;
    for (int k = 0; k <= n; k++) {
        const stage *s = &ws->st[k];
        for (int i = 0; i < NX; i++) {
            for (int j = 0; j < NX; j++) qm[(k * NX + i) * NX + j] = s->Q[i + LD * j];
            qv[k * NX + i] = s->q[i];
            if (k == n) continue;
            for (int j = 0; j < NX; j++) a[(k * NX + i) * NX + j] = s->A[i + LD * j];
            for (int j = 0; j < NU; j++) b[(k * NX + i) * NU + j] = s->B[i + LD * j];
            c[k * NX + i] = s->c[i];
        }
    }
    const size_t m = sizeof(double) * (size_t)(NU * n);
    memcpy(rg, ws->rg, m);
    memcpy(rate, ws->rate, m);
    memcpy(lo, ws->lo, m);
    memcpy(hi, ws->hi, m);
    memcpy(du, ws->du, m);
}

/* Solve a QP exported by apc_qp_export (same horizon and weights as this workspace) from the
 * active set act0, as a step would: du (n, NU) gets the solution, *seconds the solve's wall time,
 * *iterations its active-set iterations. 1 when optimal. The workspace's iterate is untouched;
 * its QP data and active set are replaced. */
int apc_qp_replay(apc_ws *ws, const double *a, const double *b, const double *c,
                  const double *qm, const double *qv, const double *rg, const double *rate,
                  const double *lo, const double *hi, const signed char *act0, double *du,
                  double *seconds, int *iterations)
{
    const int n = ws->n;
    for (int k = 0; k <= n; k++) {
        stage *s = &ws->st[k];
        memset(s->Q, 0, sizeof s->Q);
        memset(s->q, 0, sizeof s->q);
        memset(s->A, 0, sizeof s->A);
        memset(s->B, 0, sizeof s->B);
        memset(s->c, 0, sizeof s->c);
        for (int i = 0; i < NX; i++) {
            for (int j = 0; j < NX; j++) s->Q[i + LD * j] = qm[(k * NX + i) * NX + j];
            s->q[i] = qv[k * NX + i];
            if (k == n) continue;
            for (int j = 0; j < NX; j++) s->A[i + LD * j] = a[(k * NX + i) * NX + j];
            for (int j = 0; j < NU; j++) s->B[i + LD * j] = b[(k * NX + i) * NU + j];
            s->c[i] = c[k * NX + i];
        }
    }
    const size_t m = sizeof(double) * (size_t)(NU * n);
    memcpy(ws->rg, rg, m);
    memcpy(ws->rate, rate, m);
    memcpy(ws->lo, lo, m);
    memcpy(ws->hi, hi, m);
    memcpy(ws->act, act0, (size_t)(NU * n));
    const double t0 = now_s();
    const int ok = solve_qp(ws);
    *seconds = now_s() - t0;
    *iterations = ws->stats.qp_iterations;
    memcpy(du, ws->du, m);
    return ok;
}
