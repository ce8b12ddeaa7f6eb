/*
 * softctl generated MPC: one real-time-iteration step of the pressure MPC in plain C.
 *
 * Written by `softctl export c` (softctl.export.export_c) for one model, horizon and
 * knot list; softctl_mpc_config.h says which. The step is the one of
 * softctl.control.mpc.RTIController with qp_solver="daqp":
 *
 *   1. offset-free correction: filter the difference between the measured tip (a tip
 *      tracker, or the tip of the measured pose: length, bending angle alpha,
 *      bending-plane angle beta) and the model tip; a measured tip farther than
 *      softctl_innovation_max (m, softctl_mpc_data.h: by default the arm's reach) from the
 *      model tip is a glitch, not the arm: rejected for that step and counted
 *      (info->disturbance_rejects), and the estimate stays within that norm;
 *   2. free response of the pressure lag over the horizon (exact zero-order hold);
 *   3. model tip, soft outputs (length, bend, ...) and their Jacobians at the shifted
 *      previous plan (CasADi-generated C of the model's one definition);
 *   4. condensing into a dense QP over the knot values, Gauss-Newton Hessian;
 *   5. the QP with hard pressure bounds and rate bounds solved by DAQP (dual active set,
 *      vendored in daqp/, MIT licence), warm-started with the previous active set;
 *      if its solution breaks a linearised soft limit, the QP with the soft limits;
 *   6. a failed solve is not used: the next input of the last good plan is sent;
 *   7. the command is clipped to the pressure bounds and the rate bound.
 *
 * Units: SI. Pressures in Pa (gauge), payload in kg, tip positions in m, angles in rad.
 * Arrays are row-major. Channel c = 0 .. SOFTCTL_NX-1 is the model's pressure input c
 * (ExtenSA: c = 0 is the paper's bellows 1, at 2 pi / N).
 *
 * Memory: everything lives in the softctl_mpc struct (fixed size, no pointers to
 * allocate); softctl_mpc_init allocates DAQP's workspaces on the heap, once;
 * softctl_mpc_step allocates nothing. The struct holds the QPs' dense matrices: hundreds
 * of kB (softctl_mpc_sizeof() says how many bytes), so declare it static or global, not
 * on a thread's stack. Not thread-safe per struct; one struct per loop.
 *
 * Use: softctl_mpc_init once (checking its return code), softctl_mpc_step every
 * softctl_dt seconds (softctl_mpc_data.h: the prediction is discretised for it),
 * softctl_mpc_free at the end. Every pointer argument points to the number of values
 * its comment says; the step checks its arguments for NULL and its numbers for NaN/inf.
 * A step whose QP fails still returns SOFTCTL_OK with a safe command (the last good
 * plan's next input, clipped): info->fallback says so.
 *
 * Precision: double by default; compile with -DSOFTCTL_SINGLE (the Makefile's
 * PRECISION=single) for float everywhere (model, condensing, DAQP).
 */
#ifndef SOFTCTL_MPC_H
#define SOFTCTL_MPC_H

#include "softctl_real.h"
#include "softctl_mpc_config.h"
/* DAQP's types, by their place in the tree: an application needs only -I<tree>, and a
   types.h of its own on the include path is not taken for DAQP's */
#include "daqp/include/types.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Symbols: libsoftctl.so and libsoftctl.a export the softctl_* names only (the functions
   here and in softctl_ekf.h, the tables of softctl_mpc_data.h, the generated model
   functions). DAQP's unprefixed functions (setup_daqp, daqp_solve, ...) are local to them,
   so an application may link another DAQP beside them: the .so is linked with the version
   script softctl.map, the .a is one object (cc -r) whose other globals objcopy made local.
   Where the toolchain cannot do that (no version scripts, no objcopy) the Makefile says so
   and that library is the plain one: link the other, or compile the tree's sources into
   the application with the DAQP it uses otherwise left out. */

/* return codes of softctl_mpc_init, softctl_mpc_step, softctl_mpc_pin, softctl_mpc_unpin */
#define SOFTCTL_OK 0
#define SOFTCTL_E_INPUT (-1)   /* a NULL argument, a NaN/inf pressure or reference value, an
                                  estimated pressure outside its plausible range (the
                                  channel's bounds widened by the widest channel's span:
                                  softctl_x0_lo/softctl_x0_hi in softctl_mpc_data.h), a NaN/inf
                                  or negative payload: the controller state is unchanged */
#define SOFTCTL_E_SETUP (-2)   /* init: DAQP could not be set up (nothing left allocated);
                                  step: the struct is not set up (init failed, or after free) */
#define SOFTCTL_E_CHANNEL (-3) /* pin/unpin: channel index, or pin value, out of range */

/* pose sensors for the offset-free correction; a flag of 0 means "no fresh value".
   A tip tracker (has_tip) is used first, for every model; the pose (length, alpha, beta)
   only for models whose tip is the constant-curvature tip of their pose (SOFTCTL_TIP_OK). */
typedef struct {
    int has_length, has_alpha, has_beta;
    softctl_real length; /* m, length of the centreline */
    softctl_real alpha;  /* rad, bending angle (0 .. pi) */
    softctl_real beta;   /* rad, bending-plane angle */
    int has_tip;
    softctl_real tip[3]; /* m, measured tip (x, y, z), base frame */
} softctl_sensors;

/* what a step did (written by a step that returns SOFTCTL_OK; left as it was otherwise) */
typedef struct {
    int fallback;       /* 1: the QP failed, the command is the last good plan's next input
                           (or the last command once the plan is used up) */
    int soft_qp;        /* 1: the QP with the soft limits was solved */
    int qp_exitflag;    /* DAQP's exit flag of the last QP: 1 optimal, 4 optimal within the
                           tolerance (both used); < 0 failed (-1 infeasible, -4 the
                           iteration limit softctl_max_iter, ...: daqp/include/constants.h) */
    int qp_iterations;  /* DAQP iterations (both QPs; bounded by max_iter each) */
    softctl_real disturbance[3]; /* m, output-disturbance estimate added to the model tip */
    softctl_real mu;    /* proximal weight used */
    int disturbance_rejected;  /* 1: this step's measured tip was rejected: its innovation
                                  exceeds softctl_innovation_max */
    long disturbance_rejects;  /* measured tips rejected since init */
    softctl_real innovation;   /* m, |measured tip - model tip| of this step's measurement
                                  (inf when its square overflows); -1: no measurement */
} softctl_mpc_info;

typedef struct {
    /* controller state */
    softctl_real hist[SOFTCTL_NH * SOFTCTL_NX];  /* commands u_{-d-1} .. u_{-1}, Pa */
    softctl_real u_last[SOFTCTL_NX];             /* last command sent, Pa */
    softctl_real Ubar[SOFTCTL_NU];               /* shifted plan (scaled knots) */
    softctl_real plan[SOFTCTL_N * SOFTCTL_NX];   /* last good plan, Pa per step */
    int has_plan, plan_index;
    softctl_real d[3];                           /* output disturbance, m */
    long disturbance_rejects;                    /* measured tips rejected */
    softctl_real mu;
    int pinned[SOFTCTL_NX];
    softctl_real pin_value[SOFTCTL_NX];
    long steps;
    long route[5];   /* QP solves by route: see softctl_mpc_routes */
    /* per-step work arrays */
    softctl_real F[SOFTCTL_N * SOFTCTL_NX];
    softctl_real X[SOFTCTL_N * SOFTCTL_NX];
    softctl_real tip[SOFTCTL_N * 3];
    softctl_real jt[SOFTCTL_N * SOFTCTL_NX * 3];
    softctl_real cons[SOFTCTL_N * SOFTCTL_NSOFT_1];
    softctl_real jct[SOFTCTL_N * SOFTCTL_NX * SOFTCTL_NSOFT_1];
    softctl_real P[SOFTCTL_NX * SOFTCTL_NU];   /* a stage's Tsw[k, w] (J_k' J_k)[c, w mod n] */
    softctl_real Hk[SOFTCTL_NU * SOFTCTL_NU];
    softctl_real g[SOFTCTL_NU];
    softctl_real klo[SOFTCTL_NU], khi[SOFTCTL_NU];
    softctl_real chol[SOFTCTL_NU * SOFTCTL_NU];  /* Cholesky factor of the limit-free QP's H */
    softctl_real zwork[SOFTCTL_NU];
    softctl_real zmin[SOFTCTL_NU];              /* the limit-free QP's unconstrained minimiser */
    softctl_real rinv[SOFTCTL_NU * SOFTCTL_NU];  /* R^-1 by rows, when a step needs it */
    int factored, rinv_done;                     /* this step: chol/zmin valid, rinv formed */
    softctl_real hinv_max, hmax;                 /* max (H^-1)_ii and max H_ii, with rinv */
    /* the two QPs as DAQP's least-distance problems in u = R (z - z_min) (see ldp_solve),
       rows in the QPs' order, n = SOFTCTL_NU (0) or SOFTCTL_NZS (1) columns */
    softctl_real ldpA[2][SOFTCTL_M_SOFT * SOFTCTL_NZS];
    softctl_real ldpbu[2][SOFTCTL_M_SOFT], ldpbl[2][SOFTCTL_M_SOFT];
    int ldpsense[2][SOFTCTL_M_SOFT];
    softctl_real ldpu[2][SOFTCTL_NZS];
    DAQPProblem ldp[2];
    DAQPWorkspace ldpwork[2];
    /* the two QPs: 0 without soft limits, 1 with them */
    softctl_real qH[2][SOFTCTL_NZS * SOFTCTL_NZS];
    softctl_real qf[2][SOFTCTL_NZS];
    softctl_real qA[2][SOFTCTL_MA_SOFT * SOFTCTL_NZS];
    softctl_real qbu[2][SOFTCTL_M_SOFT], qbl[2][SOFTCTL_M_SOFT];
    int qsense[2][SOFTCTL_M_SOFT];
    softctl_real qx[2][SOFTCTL_NZS];
    softctl_real qlam[2][SOFTCTL_M_SOFT];
    softctl_real qlam_warm[2][SOFTCTL_M_SOFT];
    int qwarm[2];
    DAQPProblem qp[2];
    DAQPWorkspace work[2];
    DAQPSettings qsettings;
    int n_qp, used_qp, ready;
    /* CasADi work */
    const casadi_real *c_arg[SOFTCTL_CASADI_ARG];
    casadi_real *c_res[SOFTCTL_CASADI_RES];
    casadi_int c_iw[SOFTCTL_CASADI_IW];
    casadi_real c_w[SOFTCTL_CASADI_W];
} softctl_mpc;

/* Set up: state at rest with the command u_init (SOFTCTL_NX values, Pa; NULL = zeros),
   clipped to the pressure bounds. Allocates DAQP's workspaces (call once; to start
   again, softctl_mpc_free first). Returns SOFTCTL_OK, SOFTCTL_E_INPUT (m NULL, or a
   NaN/inf in u_init) or SOFTCTL_E_SETUP; after an error nothing is allocated and the
   step refuses to run (SOFTCTL_E_SETUP). */
int softctl_mpc_init(softctl_mpc *m, const softctl_real *u_init);

/* Free DAQP's workspaces (a second call does nothing). */
void softctl_mpc_free(softctl_mpc *m);

/* One controller step.
   x0      : estimated bellows pressures, SOFTCTL_NX values, Pa
   payload : estimated payload, kg (>= 0; ignored by models without a payload)
   ref     : tip reference at t + dt, ..., t + N dt: SOFTCTL_N rows of (x, y, z), m
   sensors : pose sensors for the offset-free correction, or NULL
   u_out   : the command to send now, SOFTCTL_NX values, Pa: within the pressure bounds
             (softctl_mpc_bounds), at most softctl_rate_max (Pa, softctl_mpc_data.h)
             from the last command
   info    : what the step did, or NULL
   Returns SOFTCTL_OK; SOFTCTL_E_INPUT (a NULL m, x0, ref or u_out, a NaN/inf in x0 or ref,
   an x0[c] outside [softctl_x0_lo[c], softctl_x0_hi[c]] (a sensor fault or a unit error:
   the bounds widened by the widest channel's span on either side), payload NaN/inf or < 0)
   or SOFTCTL_E_SETUP (not set up): then u_out (when not NULL) is the last command sent, the
   controller state and info are unchanged, and the step does not count. A reference out
   of reach is not an error: the step steers as close as the bounds and soft limits let
   it (info->soft_qp). A NaN/inf sensor value is not used: the correction from the tip
   tracker (or from the pose) skips this step (not counted as a reject). A finite measured
   tip farther than softctl_innovation_max from the model tip is not used either, and is
   counted (info->disturbance_rejected, info->disturbance_rejects). */
int softctl_mpc_step(softctl_mpc *m, const softctl_real *x0, softctl_real payload,
                     const softctl_real *ref, const softctl_sensors *sensors,
                     softctl_real *u_out, softctl_mpc_info *info);

/* How the step's QPs were solved since init, 5 counts: the limit-free QP by its
   unconstrained minimiser (no row active), by DAQP on the least-distance form built from
   the step's own factorisation (rows active or a pinned channel), by DAQP on the QP (a
   pivot or the condition where DAQP regularises, or the least-distance solve failed);
   the QP with the soft limits on the least-distance form, and by DAQP on the QP. */
void softctl_mpc_routes(const softctl_mpc *m, long *counts);

/* Command channel c (0 .. SOFTCTL_NX-1) to value (Pa, within its bounds) instead of
   optimising it (ramps there at the rate bound); softctl_mpc_unpin releases it.
   Return SOFTCTL_OK, SOFTCTL_E_CHANNEL or SOFTCTL_E_INPUT (m NULL); nothing changed on
   an error. */
int softctl_mpc_pin(softctl_mpc *m, int c, softctl_real value);
int softctl_mpc_unpin(softctl_mpc *m, int c);

/* sizes for bindings: bytes of softctl_mpc; bytes of softctl_real (8, or 4 with
   SOFTCTL_SINGLE); channels SOFTCTL_NX, horizon SOFTCTL_N and knots SOFTCTL_K; the
   pressure bounds lo[c] <= u[c] <= hi[c] of each channel (SOFTCTL_NX values each, Pa) */
int softctl_mpc_sizeof(void);
int softctl_real_size(void);
void softctl_mpc_dims(int *nx, int *n, int *k);
void softctl_mpc_bounds(softctl_real *lo, softctl_real *hi);

#ifdef __cplusplus
}
#endif
#endif
