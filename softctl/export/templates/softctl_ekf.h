/*
 * softctl generated payload EKF: one step of softctl.estimation.ekf.PayloadEKF in plain C.
 *
 * State x = [P_1 .. P_NX (Pa), m (kg), (dl0 (m), with SOFTCTL_EKF_REST), (parameters,
 * SOFTCTL_EKF_NPAR of them, SI)]: bellows pressures as a first-order lag toward the
 * command (the MPC's discretisation of lag and dead time), payload, rest-length drift
 * and the estimated model parameters as random walks. Measurements: the pressure
 * sensors of the channels in softctl_ekf_channels, the length encoders (m), the IMUs
 * (alpha, beta, rad, each used as a bend vector) and, with SOFTCTL_EKF_TIP, a tip
 * tracker (x, y, z, m), each only if the EKF was exported with it and the caller flags
 * a fresh value (a stale value is the caller's to flag absent). NaN/inf or
 * out-of-range values are rejected and counted per kind. After the update a negative
 * payload mean is projected onto m = 0 (estimate projection). Same equations and
 * numbers as the Python class's lean path; no heap allocation at all.
 *
 * SOFTCTL_EKF_GENERAL 0 (one length encoder, one IMU, no tip tracker, no parameter
 * states): the measurement has scalar fields (length, alpha, beta). SOFTCTL_EKF_GENERAL 1
 * (e.g. a chain: one encoder and one IMU per segment): arrays, indexed as below
 * (generated from the Python EKF's sensor keys; 1-based segment names as in the chain
 * file), with SOFTCTL_EKF_SENSOR_<KEY> / SOFTCTL_EKF_PARAM_<NAME> index defines.
 *
@SENSOR_INDEX@
 */
#ifndef SOFTCTL_EKF_H
#define SOFTCTL_EKF_H

#include "softctl_real.h"
#include "softctl_ekf_config.h"

#ifdef __cplusplus
extern "C" {
#endif

#define SOFTCTL_EKF_NXS (SOFTCTL_EKF_NP + 1 + SOFTCTL_EKF_REST + SOFTCTL_EKF_NPAR)   /* state size */
#define SOFTCTL_EKF_NH (SOFTCTL_EKF_NL + 2 * SOFTCTL_EKF_NI)      /* pose rows of the model */
#define SOFTCTL_EKF_NZ (SOFTCTL_EKF_NP + SOFTCTL_EKF_NH + 3 * SOFTCTL_EKF_TIP)   /* largest measurement */

#if SOFTCTL_EKF_GENERAL
typedef struct {
    const softctl_real *pressures;            /* SOFTCTL_EKF_NP measured pressures, Pa, or NULL */
    int has_length[SOFTCTL_EKF_NL_1];         /* 1: length[i] is a fresh value */
    softctl_real length[SOFTCTL_EKF_NL_1];    /* m */
    int has_imu[SOFTCTL_EKF_NI_1];            /* 1: alpha[i], beta[i] are a fresh pair */
    softctl_real alpha[SOFTCTL_EKF_NI_1];     /* rad */
    softctl_real beta[SOFTCTL_EKF_NI_1];      /* rad */
    int has_tip;                              /* 1: tip is a fresh value (SOFTCTL_EKF_TIP only) */
    softctl_real tip[3];                      /* x, y, z, m, base frame */
} softctl_ekf_meas;
#else
typedef struct {
    const softctl_real *pressures; /* SOFTCTL_EKF_NP measured pressures, Pa, or NULL */
    int has_length, has_imu;
    softctl_real length;           /* m */
    softctl_real alpha, beta;      /* rad */
} softctl_ekf_meas;
#endif

typedef struct {
    softctl_real pressures[SOFTCTL_EKF_NP]; /* Pa */
    softctl_real payload;                   /* kg, >= 0 */
    softctl_real payload_std;               /* kg */
    softctl_real rest_length_offset;        /* m (0 without SOFTCTL_EKF_REST) */
    softctl_real nis;                       /* normalised innovation squared, NaN if no update */
    int dim_z;                              /* measurements used in this step */
#if SOFTCTL_EKF_GENERAL
    softctl_real params[SOFTCTL_EKF_NPAR_1];     /* the parameter states, SI (index list above) */
    softctl_real params_std[SOFTCTL_EKF_NPAR_1]; /* their standard deviations */
#endif
} softctl_ekf_estimate;

typedef struct {
    softctl_real x[SOFTCTL_EKF_NXS];
    softctl_real P[SOFTCTL_EKF_NXS * SOFTCTL_EKF_NXS];
    softctl_real queue[(SOFTCTL_EKF_DEAD + 2) * SOFTCTL_EKF_NP];
    int n_queue;
    softctl_real command[SOFTCTL_EKF_NP];
    int has_command, initialised;
    long steps, updates, rejected_pressure, rejected_length, rejected_imu, rejected_tip;
    /* work */
    softctl_real z[SOFTCTL_EKF_NZ], hx[SOFTCTL_EKF_NZ], H[SOFTCTL_EKF_NZ * SOFTCTL_EKF_NXS];
    softctl_real rdiag[SOFTCTL_EKF_NZ], roff[SOFTCTL_EKF_NZ], R[SOFTCTL_EKF_NZ * SOFTCTL_EKF_NZ];
    softctl_real PHt[SOFTCTL_EKF_NXS * SOFTCTL_EKF_NZ], S[SOFTCTL_EKF_NZ * SOFTCTL_EKF_NZ];
    softctl_real Si[SOFTCTL_EKF_NZ * SOFTCTL_EKF_NZ], K[SOFTCTL_EKF_NXS * SOFTCTL_EKF_NZ];
    softctl_real hm[SOFTCTL_EKF_NH + 1], Jm[(SOFTCTL_EKF_NH + 1) * SOFTCTL_EKF_NXS];
    softctl_real ht[3], Jt[3 * SOFTCTL_EKF_NXS];
    const casadi_real *c_arg[SOFTCTL_CASADI_ARG];
    casadi_real *c_res[SOFTCTL_CASADI_RES];
    casadi_int c_iw[SOFTCTL_CASADI_IW];
    casadi_real c_w[SOFTCTL_CASADI_W];
} softctl_ekf;

/* Start state: the exported initial state (payload, parameters) and covariances. */
void softctl_ekf_init(softctl_ekf *e);

/* The command (SOFTCTL_EKF_NP values, Pa) sent to the valves for the coming step. */
int softctl_ekf_set_command(softctl_ekf *e, const softctl_real *u);

/* Predict with the command, update with the flagged measurements; out may be NULL.
   Returns 0, or -1 for a non-finite command given before. */
int softctl_ekf_step(softctl_ekf *e, const softctl_ekf_meas *y, softctl_ekf_estimate *out);

/* Counters into c[6]: steps, updates, rejected pressure, length, IMU and tip values. */
void softctl_ekf_counters(const softctl_ekf *e, long *c);

int softctl_ekf_sizeof(void);

#ifdef __cplusplus
}
#endif
#endif
