/* Balanced allocation, compiled: the semismooth Newton method on the variance QP's dual of
 * flightstack/control/allocation.py (its docstring has the derivation).
 *
 * min |f|^2 subject to G f = u (4 rows) and lo <= f <= hi. The dual has four unknowns:
 * f(lambda) = clip(G' lambda, lo, hi), and Newton's method on G f(lambda) = u with the Jacobian
 * G diag(free) G' converges in a few O(n) steps; from the previous solution's multipliers one
 * step usually lands (the map is piecewise linear, the active set rarely changes between
 * control periods). A step that does not reduce the residual is backtracked on the concave dual
 * objective. G is row-major (4 x n).
 */
#include <math.h>
#include <string.h>

static void forces(const double *g, const double *lo, const double *hi, const double *lam, int n,
                   double *s, double *f)
{
    for (int j = 0; j < n; j++) {
        const double v = g[j] * lam[0] + g[n + j] * lam[1] + g[2 * n + j] * lam[2]
                         + g[3 * n + j] * lam[3];
        s[j] = v;
        f[j] = v < lo[j] ? lo[j] : (v > hi[j] ? hi[j] : v);
    }
}

static double residual(const double *g, const double *f, const double *u, int n, double *r)
{
    double worst = 0.0;
    for (int i = 0; i < 4; i++) {
        double v = -u[i];
        for (int j = 0; j < n; j++) v += g[i * n + j] * f[j];
        r[i] = v;
        if (fabs(v) > worst) worst = fabs(v);
    }
    return worst;
}

/* u.lam + min_f (|f|^2/2 - lam.G f) at f = clip(G' lam) */
static double dual(const double *lam, const double *u, const double *s, const double *f, int n)
{
    double v = u[0] * lam[0] + u[1] * lam[1] + u[2] * lam[2] + u[3] * lam[3];
    for (int j = 0; j < n; j++) v += 0.5 * f[j] * f[j] - s[j] * f[j];
    return v;
}

/* solve the 4 x 4 system a x = b in place (Gaussian elimination, partial pivoting); 0 when
 * singular */
static int solve4(double *a, double *b)
{
    for (int c = 0; c < 4; c++) {
        int p = c;
        for (int r = c + 1; r < 4; r++)
            if (fabs(a[r * 4 + c]) > fabs(a[p * 4 + c])) p = r;
        if (!(fabs(a[p * 4 + c]) > 0.0)) return 0;
        if (p != c) {
            for (int k = 0; k < 4; k++) {
                const double t = a[c * 4 + k];
                a[c * 4 + k] = a[p * 4 + k];
                a[p * 4 + k] = t;
            }
            const double t = b[c];
            b[c] = b[p];
            b[p] = t;
        }
        for (int r = c + 1; r < 4; r++) {
            const double m = a[r * 4 + c] / a[c * 4 + c];
            for (int k = c; k < 4; k++) a[r * 4 + k] -= m * a[c * 4 + k];
            b[r] -= m * b[c];
        }
    }
    for (int r = 3; r >= 0; r--) {
        double v = b[r];
        for (int k = r + 1; k < 4; k++) v -= a[r * 4 + k] * b[k];
        b[r] = v / a[r * 4 + r];
    }
    return 1;
}

/* One allocation problem and its buffers, filled once by the caller (one pointer per call). */
typedef struct {
    const double *g, *lo, *hi; /* G (4 x n, row-major), bounds (n) */
    const double *u;           /* the wrench to allocate (4) */
    double *lam;               /* multipliers: the warm start in, the solution out */
    double *f, *achieved;      /* forces (n), G f (4) */
    double *work;              /* 3 n doubles */
    int n, max_iter;
    double tol, reg;           /* residual tolerance (times 1 + max |u|), Jacobian regulariser */
} alloc_problem;

static int newton(const double *g, const double *lo, const double *hi, const double *u, int n,
                  double tol, int max_iter, double reg, double *lam, double *f, double *achieved,
                  double *work);

/* Allocate: the Newton steps taken (>= 0) when G f = u is met, -1 when u is not attainable
 * (the multipliers are zeroed; the caller falls back to the prioritised allocation), -2 when u
 * is not finite. */
int alloc_solve(const alloc_problem *a)
{
    for (int i = 0; i < 4; i++)
        if (!isfinite(a->u[i])) return -2;
    return newton(a->g, a->lo, a->hi, a->u, a->n, a->tol, a->max_iter, a->reg, a->lam, a->f,
                  a->achieved, a->work);
}

static int newton(const double *g, const double *lo, const double *hi, const double *u, int n,
                  double tol, int max_iter, double reg, double *lam, double *f, double *achieved,
                  double *work)
{
    double *s = work, *s_new = work + n, *f_new = work + 2 * n;
    double r[4], r_new[4];
    if (!(lam[0] != 0.0 || lam[1] != 0.0 || lam[2] != 0.0 || lam[3] != 0.0)) {
        /* the unbounded least-norm solution's multipliers: (G G') lam = u */
        double a[16], b[4];
        for (int i = 0; i < 4; i++) {
            for (int k = 0; k < 4; k++) {
                double v = 0.0;
                for (int j = 0; j < n; j++) v += g[i * n + j] * g[k * n + j];
                a[i * 4 + k] = v;
            }
            b[i] = u[i];
        }
        if (solve4(a, b))
            memcpy(lam, b, sizeof b);
        else
            memset(lam, 0, 4 * sizeof(double));
    }
    double umax = 0.0;
    for (int i = 0; i < 4; i++) umax = fmax(umax, fabs(u[i]));
    const double scale = tol * (1.0 + umax);
    forces(g, lo, hi, lam, n, s, f);
    double rmax = residual(g, f, u, n, r);
    for (int it = 1; it <= max_iter; it++) {
        if (rmax <= scale) {
            for (int i = 0; i < 4; i++) achieved[i] = r[i] + u[i];
            return it - 1;
        }
        double jac[16], step[4];
        for (int i = 0; i < 4; i++)
            for (int k = 0; k < 4; k++) {
                double v = 0.0;
                for (int j = 0; j < n; j++)
                    if (s[j] >= lo[j] && s[j] <= hi[j]) v += g[i * n + j] * g[k * n + j];
                jac[i * 4 + k] = v + (i == k ? reg : 0.0);
            }
        memcpy(step, r, sizeof r);
        if (!solve4(jac, step)) break;
        double lam_new[4];
        for (int i = 0; i < 4; i++) lam_new[i] = lam[i] - step[i];
        forces(g, lo, hi, lam_new, n, s_new, f_new);
        double rmax_new = residual(g, f_new, u, n, r_new);
        if (rmax_new >= rmax) {
            /* the full step did not help: backtrack on the concave dual objective */
            const double q0 = dual(lam, u, s, f, n);
            double t = 0.5;
            int found = 0;
            for (int b = 0; b < 40; b++) {
                for (int i = 0; i < 4; i++) lam_new[i] = lam[i] - t * step[i];
                forces(g, lo, hi, lam_new, n, s_new, f_new);
                if (dual(lam_new, u, s_new, f_new, n) >= q0 - 1e-13 * (1.0 + fabs(q0))) {
                    found = 1;
                    break;
                }
                t *= 0.5;
            }
            if (!found) break;
            rmax_new = residual(g, f_new, u, n, r_new);
        }
        memcpy(lam, lam_new, sizeof lam_new);
        memcpy(s, s_new, sizeof(double) * (size_t)n);
        memcpy(f, f_new, sizeof(double) * (size_t)n);
        memcpy(r, r_new, sizeof r);
        rmax = rmax_new;
        double lmax = 0.0;
        int finite = 1;
        for (int i = 0; i < 4; i++) {
            lmax = fmax(lmax, fabs(lam[i]));
            finite = finite && isfinite(lam[i]);
        }
        if (lmax > 1e9 || !finite) break; /* multipliers diverge: u is not attainable */
    }
    memset(lam, 0, 4 * sizeof(double));
    return -1;
}
