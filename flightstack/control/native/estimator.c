/* The leader's state estimator, compiled: the filter of flightstack/control/estimation.py (its
 * docstring describes the model) with its state in one struct that Python reads and writes
 * through numpy views.
 *
 * Two small Kalman filters at the control rate, each one model shared by the three axes:
 * translation per world axis [p, v, d] and rotation per body axis [theta, w, d_alpha, b_gyro]
 * (an error state about the nominal quaternion). Motion capture is compared with the estimate
 * stored for its time (a short ring of positions and attitudes) through the delayed state's row
 * H = [1, -D, D^2/2, 0]; the correction lands on the present and is carried back into the ring.
 * The quaternion formulas are CasADi-generated from flightstack.model.rotations (est_model.h).
 *
 * Storage: row-major, as numpy's (rows, columns) C-order arrays: lin[axis][p, v, d],
 * att[axis][theta, w, d_alpha, b], p_lin (3 x 3), p_att (4 x 4).
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "est_model.h"

#define NHMAX 256
#define D_LIN_PRIOR 4.0   /* the disturbances' variances at the start, (m/s^2)^2 */
#define D_ATT_PRIOR 100.0 /* and (rad/s^2)^2 */
/* ... and from lift-off: narrower, so that the lift-off's transient (the gear's last push and
 * torque) is not taken for a disturbance; the flight's first second teaches the rest (measured
 * on 3x1, seed 2: the take-off's tilt 2.8 deg with the starting variances, 2.1 with a quarter
 * of their spread, 1.4 with a tenth, 1.3 with a twentieth) */
#define GROUND_LIN_VAR 0.04
#define GROUND_ATT_VAR 1.0

typedef struct {
    /* model */
    double dt, mass, g;
    double inertia[9], inertia_inv[9];
    double f3[9], f4[16], q3[9], q4[16], b3[3];
    double max_speed, max_dist, max_rate, max_dist_rot;
    double latency, time_tol, pos_var, att_var, gyro_var, gate, reacquire;
    /* state */
    double lin[9];
    double att[12];
    double q[4];
    double p_lin[9];
    double p_att[16];
    double t;
    int initialised;
    int grounded; /* standing on the landing gear (see est_predict) */
    /* history of positions and attitudes, a ring */
    int n_hist, head;
    double t_hist[NHMAX], p_hist[3 * NHMAX], q_hist[4 * NHMAX];
    /* health */
    double last_accept;
    long accepted, refused_gate, refused_time, reacquired;
    double nis_sum;
} est_ws;

/* ---------------------------------------------------------------- quaternions (generated) */

#define CG_W 512 /* work sizes of the generated functions, checked at creation */
#define CG_IW 64

typedef int (*cg_fn)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
typedef int (*cg_work_fn)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);

static void call(cg_fn f, const double *a, const double *b, double *out)
{
    casadi_int iw[CG_IW];
    casadi_real w[CG_W];
    const double *arg[2] = {a, b};
    double *res[1] = {out};
    f(arg, res, iw, w, 0);
}

static int fits(cg_work_fn work)
{
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    return sz_arg <= 2 && sz_res <= 1 && sz_iw <= CG_IW && sz_w <= CG_W;
}

static void qmul(const double *a, const double *b, double *out) { call(est_qmul, a, b, out); }
static void qexp(const double *r, double *out) { call(est_qexp, r, NULL, out); }
static void qlog(const double *q, double *out) { call(est_qlog, q, NULL, out); }

static void normalise(double *q)
{
    const double s = 1.0 / sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int i = 0; i < 4; i++) q[i] *= s;
}

/* q <- q * exp(r) */
static void rotate_by(double *q, const double *r)
{
    double dq[4], out[4];
    qexp(r, dq);
    qmul(q, dq, out);
    memcpy(q, out, sizeof out);
}

/* ---------------------------------------------------------------- small matrices */

/* c = f p f' + q (n x n, row-major) */
static void propagate(const double *f, double *p, const double *q, int n)
{
    double fp[16], out[16];
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double s = 0.0;
            for (int l = 0; l < n; l++) s += f[i * n + l] * p[l * n + j];
            fp[i * n + j] = s;
        }
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double s = q[i * n + j];
            for (int l = 0; l < n; l++) s += fp[i * n + l] * f[j * n + l];
            out[i * n + j] = s;
        }
    memcpy(p, out, sizeof(double) * (size_t)(n * n));
}

static double clip(double v, double lim)
{
    return v < -lim ? -lim : (v > lim ? lim : v);
}

/* the estimate's physical limits: beyond them the model, not the body, has run away */
static void limit(est_ws *ws)
{
    for (int i = 0; i < 3; i++) {
        ws->lin[3 * i + 1] = clip(ws->lin[3 * i + 1], ws->max_speed);
        ws->lin[3 * i + 2] = clip(ws->lin[3 * i + 2], ws->max_dist);
        ws->att[4 * i + 1] = clip(ws->att[4 * i + 1], ws->max_rate);
        ws->att[4 * i + 2] = clip(ws->att[4 * i + 2], ws->max_dist_rot);
    }
}

static void store(est_ws *ws)
{
    const int k = ws->head = (ws->head + 1) % ws->n_hist;
    ws->t_hist[k] = ws->t;
    for (int i = 0; i < 3; i++) ws->p_hist[3 * k + i] = ws->lin[3 * i];
    memcpy(ws->q_hist + 4 * k, ws->q, sizeof ws->q);
}

/* The stored position and attitude at time t (linear, normalised-linear interpolation between
 * the entries around it); 0 when t is outside the ring. Entries are in time order going back
 * from `head`; index j counts back from the newest. */
static int stored_at(const est_ws *ws, double t, double *p, double *q)
{
    const int n = ws->n_hist;
#define RING(j) ((ws->head - (j) + n) % n)
    int valid = 0;
    while (valid < n && isfinite(ws->t_hist[RING(valid)])) valid++;
    if (valid == 0) return 0;
    if (t < ws->t_hist[RING(valid - 1)] - 1e-9 || t > ws->t_hist[ws->head] + 1e-9) return 0;
    if (valid == 1) {
        memcpy(p, ws->p_hist + 3 * ws->head, 3 * sizeof(double));
        memcpy(q, ws->q_hist + 4 * ws->head, 4 * sizeof(double));
        return 1;
    }
    int b = -1; /* the oldest entry at or after t */
    for (int j = 0; j < valid && ws->t_hist[RING(j)] >= t; j++) b = j;
    if (b < 0) b = 0;
    if (b > valid - 2) b = valid - 2;
    const int kb = RING(b), ka = RING(b + 1);
#undef RING
    const double span = ws->t_hist[kb] - ws->t_hist[ka];
    double w = span <= 0 ? 0.0 : (t - ws->t_hist[ka]) / span;
    w = w < 0.0 ? 0.0 : (w > 1.0 ? 1.0 : w);
    const double *qa = ws->q_hist + 4 * ka, *qb = ws->q_hist + 4 * kb;
    const double dot = qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3];
    const double sgn = dot < 0 ? -1.0 : 1.0;
    for (int i = 0; i < 3; i++)
        p[i] = (1 - w) * ws->p_hist[3 * ka + i] + w * ws->p_hist[3 * kb + i];
    for (int i = 0; i < 4; i++) q[i] = (1 - w) * qa[i] + w * sgn * qb[i];
    normalise(q);
    return 1;
}

/* Add a correction to the present state and carry it back into the stored history. */
static void apply(est_ws *ws, const double *d_lin, const double *d_att)
{
    for (int i = 0; i < 9; i++) ws->lin[i] += d_lin[i];
    for (int i = 0; i < 3; i++)
        for (int j = 1; j < 4; j++) ws->att[4 * i + j] += d_att[4 * i + j];
    limit(ws);
    const double r[3] = {d_att[0], d_att[4], d_att[8]};
    rotate_by(ws->q, r);
    normalise(ws->q);
    for (int k = 0; k < ws->n_hist; k++) {
        const double age = isfinite(ws->t_hist[k]) ? ws->t - ws->t_hist[k] : 0.0;
        const double back[3] = {1.0, -age, 0.5 * age * age};
        double half[3];
        for (int i = 0; i < 3; i++) {
            double dp = 0.0, da = 0.0;
            for (int j = 0; j < 3; j++) {
                dp += back[j] * d_lin[3 * i + j];
                da += back[j] * d_att[4 * i + j];
            }
            ws->p_hist[3 * k + i] += dp;
            half[i] = 0.5 * da;
        }
        double dq[4] = {1.0, half[0], half[1], half[2]}, out[4];
        normalise(dq);
        qmul(ws->q_hist + 4 * k, dq, out);
        memcpy(ws->q_hist + 4 * k, out, sizeof out);
    }
}

/* One rotation-filter update on the present state only (innovation y per axis, row h, noise
 * variance r). */
static void correct_rotation_now(est_ws *ws, const double *y, const double *h, double r)
{
    double ph[4], k[4];
    for (int i = 0; i < 4; i++) {
        double s = 0.0;
        for (int j = 0; j < 4; j++) s += ws->p_att[4 * i + j] * h[j];
        ph[i] = s;
    }
    double sv = r;
    for (int i = 0; i < 4; i++) sv += h[i] * ph[i];
    for (int i = 0; i < 4; i++) k[i] = ph[i] / sv;
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) ws->p_att[4 * i + j] -= k[i] * ph[j];
    double theta[3];
    for (int a = 0; a < 3; a++) {
        for (int j = 1; j < 4; j++) ws->att[4 * a + j] += y[a] * k[j];
        theta[a] = y[a] * k[0];
    }
    limit(ws);
    rotate_by(ws->q, theta);
    normalise(ws->q);
}

/* ---------------------------------------------------------------- the public interface */

est_ws *est_create(int n_hist)
{
    if (n_hist < 4 || n_hist > NHMAX) return NULL;
    if (!(fits(est_qmul_work) && fits(est_qexp_work) && fits(est_qlog_work)
          && fits(est_body_z_work)))
        return NULL;
    est_ws *ws = calloc(1, sizeof(est_ws));
    if (!ws) return NULL;
    ws->n_hist = n_hist;
    for (int k = 0; k < NHMAX; k++) ws->t_hist[k] = -INFINITY;
    ws->q[0] = 1.0;
    ws->last_accept = -INFINITY;
    return ws;
}

void est_destroy(est_ws *ws) { free(ws); }

/* model: dt, mass, gravity, inertia (9), its inverse (9), f3 (9), f4 (16), q3 (9), q4 (16),
 * limits (speed, disturbance, rate, angular disturbance), latency, time
 * tolerance, position and attitude noise variances, gyro noise variance, gate, reacquire time */
void est_configure(est_ws *ws, const double *m)
{
    ws->dt = m[0];
    ws->mass = m[1];
    ws->g = m[2];
    memcpy(ws->inertia, m + 3, 9 * sizeof(double));
    memcpy(ws->inertia_inv, m + 12, 9 * sizeof(double));
    memcpy(ws->f3, m + 21, 9 * sizeof(double));
    memcpy(ws->f4, m + 30, 16 * sizeof(double));
    memcpy(ws->q3, m + 46, 9 * sizeof(double));
    memcpy(ws->q4, m + 55, 16 * sizeof(double));
    ws->max_speed = m[71];
    ws->max_dist = m[72];
    ws->max_rate = m[73];
    ws->max_dist_rot = m[74];
    ws->latency = m[75];
    ws->time_tol = m[76];
    ws->pos_var = m[77];
    ws->att_var = m[78];
    ws->gyro_var = m[79];
    ws->gate = m[80];
    ws->reacquire = m[81];
    ws->b3[0] = 0.5 * ws->dt * ws->dt;
    ws->b3[1] = ws->dt;
    ws->b3[2] = 0.0;
}

double *est_lin(est_ws *ws) { return ws->lin; }
double *est_att(est_ws *ws) { return ws->att; }
double *est_q(est_ws *ws) { return ws->q; }
double *est_p_lin(est_ws *ws) { return ws->p_lin; }
double *est_p_att(est_ws *ws) { return ws->p_att; }
double est_time(const est_ws *ws) { return ws->t; }
int est_initialised(const est_ws *ws) { return ws->initialised; }
void est_set_grounded(est_ws *ws, int grounded) { ws->grounded = grounded; }
int est_grounded(const est_ws *ws) { return ws->grounded; }

/* health: since the last accepted sample, accepted, refused by the gate, refused by time,
 * reacquired, summed NIS */
void est_health(const est_ws *ws, double *out)
{
    out[0] = ws->t - ws->last_accept;
    out[1] = (double)ws->accepted;
    out[2] = (double)ws->refused_gate;
    out[3] = (double)ws->refused_time;
    out[4] = (double)ws->reacquired;
    out[5] = ws->nis_sum;
}

/* Start at a measured pose; v, w, d_accel (force over mass), bias may be NULL (zero). */
void est_initialise(est_ws *ws, double t, const double *p, const double *q, const double *v,
                    const double *w, const double *d_accel, const double *bias)
{
    ws->t = t;
    memset(ws->lin, 0, sizeof ws->lin);
    memset(ws->att, 0, sizeof ws->att);
    for (int i = 0; i < 3; i++) {
        ws->lin[3 * i] = p[i];
        if (v) ws->lin[3 * i + 1] = v[i];
        if (d_accel) ws->lin[3 * i + 2] = d_accel[i];
        if (w) ws->att[4 * i + 1] = w[i];
        if (bias) ws->att[4 * i + 3] = bias[i];
    }
    memcpy(ws->q, q, sizeof ws->q);
    normalise(ws->q);
    memset(ws->p_lin, 0, sizeof ws->p_lin);
    memset(ws->p_att, 0, sizeof ws->p_att);
    ws->p_lin[0] = 1e-4;
    ws->p_lin[4] = 1.0;
    ws->p_lin[8] = D_LIN_PRIOR;
    ws->p_att[0] = 1e-3;
    ws->p_att[5] = 1.0;
    ws->p_att[10] = D_ATT_PRIOR;
    ws->p_att[15] = 1e-3;
    for (int k = 0; k < ws->n_hist; k++) ws->t_hist[k] = -INFINITY;
    ws->initialised = 1;
    store(ws);
    ws->last_accept = t;
}

/* The disturbance of a filter (its state 2 of n per axis, covariance p shared by the axes)
 * unknown again: zero, with the variance ``prior`` and no correlation with the rest. */
static void forget_disturbance(double *x, int n, double *p, double prior)
{
    for (int i = 0; i < 3; i++) x[n * i + 2] = 0.0;
    for (int k = 0; k < n; k++) p[n * 2 + k] = p[n * k + 2] = 0.0;
    p[n * 2 + 2] = prior;
}

/* Advance one control period under the wrench [F, Mx, My, Mz] (assembly frame). Grounded, the
 * ground's reaction holds the body: it takes up the weight the rotors do not (it pushes, never
 * pulls: a net upward force still lifts the body), the gear's friction the horizontal force
 * and its stance the moments; the disturbances (which would otherwise learn the ground's push
 * and the gear's torque and carry them into the air) stay unknown, zero with the narrow
 * GROUND_*_VAR, until the body lifts off. */
void est_predict(est_ws *ws, const double *wrench)
{
    const double dt = ws->dt;
    const int free = !ws->grounded;
    double z[3]; /* body z (down) in the world */
    call(est_body_z, ws->q, NULL, z);
    const double f_m = wrench[0] / ws->mass;
    for (int i = 0; i < 3; i++) {
        double acc = -z[i] * f_m + (i == 2 ? ws->g : 0.0);
        if (!free) acc = (i == 2 && acc < 0.0) ? acc : 0.0; /* the ground pushes, never pulls */
        double *row = ws->lin + 3 * i, out[3];
        for (int a = 0; a < 3; a++)
            out[a] = ws->f3[3 * a] * row[0] + ws->f3[3 * a + 1] * row[1]
                     + ws->f3[3 * a + 2] * row[2] + acc * ws->b3[a];
        memcpy(row, out, sizeof out);
    }
    propagate(ws->f3, ws->p_lin, ws->q3, 3);
    if (!free) forget_disturbance(ws->lin, 3, ws->p_lin, GROUND_LIN_VAR);
    double w[3], iw[3], m[3], alpha[3], r[3];
    for (int i = 0; i < 3; i++) w[i] = ws->att[4 * i + 1];
    for (int i = 0; i < 3; i++)
        iw[i] = ws->inertia[3 * i] * w[0] + ws->inertia[3 * i + 1] * w[1]
                + ws->inertia[3 * i + 2] * w[2];
    const double wxiw[3] = {w[1] * iw[2] - w[2] * iw[1], w[2] * iw[0] - w[0] * iw[2],
                            w[0] * iw[1] - w[1] * iw[0]};
    for (int i = 0; i < 3; i++) m[i] = free ? wrench[1 + i] - wxiw[i] : 0.0;
    for (int i = 0; i < 3; i++) {
        alpha[i] = ws->inertia_inv[3 * i] * m[0] + ws->inertia_inv[3 * i + 1] * m[1]
                   + ws->inertia_inv[3 * i + 2] * m[2] + ws->att[4 * i + 2];
        r[i] = w[i] * dt + 0.5 * alpha[i] * dt * dt;
    }
    rotate_by(ws->q, r);
    for (int i = 0; i < 3; i++) ws->att[4 * i + 1] = w[i] + alpha[i] * dt;
    limit(ws);
    propagate(ws->f4, ws->p_att, ws->q4, 4);
    if (!free) forget_disturbance(ws->att, 4, ws->p_att, GROUND_ATT_VAR);
    ws->t += dt;
    store(ws);
}

/* Fuse one motion-capture pose taken at t_meas; 1 when accepted. */
int est_correct_pose(est_ws *ws, double t_meas, const double *p, const double *q)
{
    const double qn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    int finite = isfinite(t_meas) && isfinite(qn);
    for (int i = 0; i < 3; i++) finite = finite && isfinite(p[i]);
    if (!finite || qn <= 0.5) {
        ws->refused_gate++;
        return 0;
    }
    if (!ws->initialised) {
        est_initialise(ws, t_meas, p, q, NULL, NULL, NULL, NULL);
        ws->accepted++;
        return 1;
    }
    double lag = ws->t - t_meas;
    if (fabs(lag - ws->latency) > ws->time_tol) {
        ws->refused_time++;
        return 0;
    }
    double p_then[3], q_then[4];
    if (!stored_at(ws, t_meas, p_then, q_then)) {
        ws->refused_time++;
        return 0;
    }
    if (lag < 0) lag = 0;
    double y_lin[3], y_att[3], q_rel[4];
    for (int i = 0; i < 3; i++) y_lin[i] = p[i] - p_then[i];
    const double conj[4] = {q_then[0], -q_then[1], -q_then[2], -q_then[3]};
    qmul(conj, q, q_rel);
    qlog(q_rel, y_att);
    const double h3[3] = {1.0, -lag, 0.5 * lag * lag};
    const double h4[4] = {1.0, -lag, 0.5 * lag * lag, 0.0};
    double ph3[3], ph4[4], s_lin, s_att;
    const double yy_lin = y_lin[0] * y_lin[0] + y_lin[1] * y_lin[1] + y_lin[2] * y_lin[2];
    const double yy_att = y_att[0] * y_att[0] + y_att[1] * y_att[1] + y_att[2] * y_att[2];
    for (int pass = 0; pass < 2; pass++) {
        s_lin = ws->pos_var;
        s_att = ws->att_var;
        for (int i = 0; i < 3; i++) {
            ph3[i] = ws->p_lin[3 * i] * h3[0] + ws->p_lin[3 * i + 1] * h3[1]
                     + ws->p_lin[3 * i + 2] * h3[2];
            s_lin += h3[i] * ph3[i];
        }
        for (int i = 0; i < 4; i++) {
            ph4[i] = ws->p_att[4 * i] * h4[0] + ws->p_att[4 * i + 1] * h4[1]
                     + ws->p_att[4 * i + 2] * h4[2];
            s_att += h4[i] * ph4[i];
        }
        if (pass == 1) break;
        const double nis = yy_lin / s_lin + yy_att / s_att;
        if (nis <= 2.0 * ws->gate) {
            ws->nis_sum += nis / 2.0;
            break;
        }
        if (ws->t - ws->last_accept <= ws->reacquire) {
            ws->refused_gate++;
            return 0;
        }
        /* lost: the model has drifted from the measurements; widen position and attitude to
         * the innovation and fuse */
        ws->reacquired++;
        ws->p_lin[0] += yy_lin / 3;
        ws->p_att[0] += yy_att / 3;
        ws->nis_sum += ws->gate;
    }
    double k3[3], k4[4], d_lin[9], d_att[12];
    for (int i = 0; i < 3; i++) k3[i] = ph3[i] / s_lin;
    for (int i = 0; i < 4; i++) k4[i] = ph4[i] / s_att;
    for (int a = 0; a < 3; a++) {
        for (int j = 0; j < 3; j++) d_lin[3 * a + j] = y_lin[a] * k3[j];
        for (int j = 0; j < 4; j++) d_att[4 * a + j] = y_att[a] * k4[j];
    }
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) ws->p_lin[3 * i + j] -= k3[i] * ph3[j];
    for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) ws->p_att[4 * i + j] -= k4[i] * ph4[j];
    apply(ws, d_lin, d_att);
    ws->accepted++;
    ws->last_accept = ws->t;
    return 1;
}

/* Fuse one body-rate sample of the gyros, taken now (noise_var < 0: the configured one). */
void est_correct_gyro(est_ws *ws, const double *rates, double noise_var)
{
    for (int i = 0; i < 3; i++)
        if (!isfinite(rates[i])) return;
    double y[3];
    for (int i = 0; i < 3; i++) y[i] = rates[i] - (ws->att[4 * i + 1] + ws->att[4 * i + 3]);
    const double h[4] = {0.0, 1.0, 0.0, 1.0};
    correct_rotation_now(ws, y, h, noise_var < 0 ? ws->gyro_var : noise_var);
}

/* Fuse an attitude taken now (the units' own estimates); 1 when accepted. */
int est_correct_attitude(est_ws *ws, const double *q, double noise_var)
{
    const double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (!ws->initialised || !isfinite(n) || n < 0.5) return 0;
    double qq[4], rel[4], y[3];
    for (int i = 0; i < 4; i++) qq[i] = q[i] / n;
    const double conj[4] = {ws->q[0], -ws->q[1], -ws->q[2], -ws->q[3]};
    qmul(conj, qq, rel);
    qlog(rel, y);
    const double h[4] = {1.0, 0.0, 0.0, 0.0};
    correct_rotation_now(ws, y, h, noise_var);
    return 1;
}
