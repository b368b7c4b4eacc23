/* The leader's control step in one call: the state (the estimate, or one handed in), the
 * disturbance estimate into APC's parameters, APC's real-time iteration, the balanced
 * allocation, the actuator model's period and the estimator's time update.
 *
 * flightstack.control.flight.FlightController does the same step part by part in Python; this
 * file only chains the compiled parts, which live in their own libraries (apc_rti.c,
 * allocation.c, estimator.c): it holds their functions and workspaces, handed over once, and the
 * addresses of the Python objects' buffers (the actuator model's wrenches, the allocation's
 * input and output), so that both ways of stepping share one state. The actuator model's period
 * (act_push) is this file's own and the Python ActuatorModel calls it too.
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <string.h>
#include <time.h>

typedef int (*apc_control_fn)(void *, double, const double *, const double *, const double *,
                              int, const double *, int, double, double *, double *);
typedef int (*alloc_solve_fn)(const void *);
typedef void (*est_predict_fn)(void *, const double *);
typedef int (*est_initialised_fn)(const void *);

typedef struct {
    /* the estimator (NULL: the state is handed in) */
    void *est;
    est_predict_fn est_predict;
    est_initialised_fn est_initialised;
    const double *est_lin; /* 3 x 3 row-major: per axis position, velocity, force / mass */
    const double *est_att; /* 3 x 4 row-major: per axis angle error, rate, torque term, bias */
    const double *est_q;   /* attitude */
    double mass_kg, force_cap_n, inertia[9]; /* row-major */
    /* APC */
    void *apc;
    apc_control_fn apc_control;
    double *apc_force, *apc_torque; /* its disturbance parameters (world force, virtual torque) */
    const double *rz_t;             /* 3 x 3 row-major: assembly to virtual body axes */
    const double *apc_fixed_torque; /* the pinned rotors' torque APC adds to the disturbance's */
    /* the balanced allocation */
    const void *alloc;
    alloc_solve_fn alloc_solve;
    double *alloc_u;                /* its input wrench */
    const double *alloc_achieved;   /* and what its forces produce */
    /* the actuator model */
    double *act_output, *act_pending; /* the wrench acting now (4), those on their way (delay x 4) */
    int delay;
    double decay;
    /* what the step produced */
    double x[13], wrench[4], u_v[4];
    double seconds[3]; /* controller (state, disturbance, APC), allocation, actuators + estimator */
    int alloc_result;  /* alloc_solve's: Newton steps, -1 not attainable, -2 not finite */
} flight_ws;

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* The actuator model's period: the command (m components) sent now goes on its way (`delay`
 * periods), the oldest arrives and the rotors follow it by the first-order lag. */
void act_push(double *output, double *pending, int delay, double decay, const double *command,
              int m)
{
    double arriving[64];
    if (m > 64) m = 64;
    if (delay > 0) {
        memcpy(arriving, pending, sizeof(double) * (size_t)m);
        memmove(pending, pending + m, sizeof(double) * (size_t)(m * (delay - 1)));
        memcpy(pending + m * (delay - 1), command, sizeof(double) * (size_t)m);
    } else {
        memcpy(arriving, command, sizeof(double) * (size_t)m);
    }
    for (int i = 0; i < m; i++) output[i] = arriving[i] + (output[i] - arriving[i]) * decay;
}

/* After the allocation: the achieved wrench into the actuator model, the estimator's time
 * update under the mean wrench of the period. */
void flight_finish(flight_ws *w, const double *achieved)
{
    const double t0 = now_s();
    double before[4], mean[4];
    memcpy(before, w->act_output, sizeof before);
    act_push(w->act_output, w->act_pending, w->delay, w->decay, achieved, 4);
    if (w->est && w->est_initialised(w->est)) {
        for (int i = 0; i < 4; i++) mean[i] = 0.5 * (before[i] + w->act_output[i]);
        w->est_predict(w->est, mean);
    }
    w->seconds[2] = now_s() - t0;
}

/* One period at mission time t on `x_given` (13; NULL: the estimate) against the reference
 * table (ntab rows of 13, spacing tab_dt). 0: done (the forces in the allocation's buffers);
 * 1: the wrench is not attainable (w->wrench: the caller allocates it with priorities and calls
 * flight_finish); 2: the wrench is not finite; 3: no state (the estimator has had no sample). */
int flight_step(flight_ws *w, double t, const double *x_given, const double *table, int ntab,
                double tab_dt)
{
    const double t0 = now_s();
    if (x_given) {
        memcpy(w->x, x_given, sizeof w->x);
    } else {
        if (!w->est || !w->est_initialised(w->est)) return 3;
        const double *lin = w->est_lin, *att = w->est_att;
        for (int i = 0; i < 3; i++) {
            w->x[i] = lin[3 * i];
            w->x[7 + i] = lin[3 * i + 1];
            w->x[10 + i] = att[4 * i + 1];
        }
        memcpy(w->x + 3, w->est_q, 4 * sizeof(double));
    }
    if (w->est) {
        /* the disturbance APC flies against: the force capped at half the weight (more is a
         * failure the estimate would only chase), the torque in the virtual frame */
        const double *lin = w->est_lin, *att = w->est_att;
        double f[3], tau[3], n2 = 0.0;
        for (int i = 0; i < 3; i++) {
            f[i] = w->mass_kg * lin[3 * i + 2];
            n2 += f[i] * f[i];
        }
        const double norm = sqrt(n2);
        const double s = norm > w->force_cap_n ? w->force_cap_n / norm : 1.0;
        for (int i = 0; i < 3; i++) {
            w->apc_force[i] = f[i] * s;
            tau[i] = w->inertia[3 * i] * att[2] + w->inertia[3 * i + 1] * att[6]
                     + w->inertia[3 * i + 2] * att[10];
        }
        for (int i = 0; i < 3; i++)
            w->apc_torque[i] = w->rz_t[3 * i] * tau[0] + w->rz_t[3 * i + 1] * tau[1]
                               + w->rz_t[3 * i + 2] * tau[2] + w->apc_fixed_torque[i];
    }
    w->apc_control(w->apc, t, w->x, w->act_output, w->act_pending, w->delay, table, ntab, tab_dt,
                   w->wrench, w->u_v);
    const double t1 = now_s();
    memcpy(w->alloc_u, w->wrench, sizeof w->wrench);
    w->alloc_result = w->alloc_solve(w->alloc);
    const double t2 = now_s();
    w->seconds[0] = t1 - t0;
    w->seconds[1] = t2 - t1;
    if (w->alloc_result == -2) return 2;
    if (w->alloc_result < 0) return 1;
    flight_finish(w, w->alloc_achieved);
    return 0;
}
