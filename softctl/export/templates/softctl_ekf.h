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
 * out-of-range values are rejected, skipped and counted per kind (softctl_ekf_counters):
 * a pressure outside softctl_ekf_p_lo .. softctl_ekf_p_hi (Pa), a length outside
 * softctl_ekf_l_lo .. softctl_ekf_l_hi (m), an IMU pair with alpha outside 0 .. pi or a
 * NaN/inf alpha or beta, a tip with a NaN/inf coordinate (the bounds are the exported
 * EKFConfig's, in softctl_ekf_data.c). The innovation gate: a valid value of a kind in
 * softctl_ekf_gate_kind (EKFConfig.gate_sensors; by default the pose sensors), from its
 * sensor's second valid reading on, whose normalised innovation squared (its own rows, given
 * all the other values of the step) exceeds softctl_ekf_gate[its rows] (the
 * chi-square quantile of EKFConfig.gate_probability; INFINITY: no gate) is left out of the step
 * and counted (softctl_ekf_gate_counters); after softctl_ekf_gate_patience gated readings in a
 * row the sensor is believed (used) until a reading passes again, and on the first of those the
 * variances of the slow states it sees (payload, rest-length drift, parameters; a pressure
 * sensor: its channel) are raised to at least their initial values (a true change, not a
 * glitch). out->accepted says which values the update used. After the update a negative payload
 * mean is projected onto m = 0 (estimate projection). Same equations and numbers as the Python
 * class's lean path; no heap allocation at all.
 *
 * Use, every tick of softctl_ekf_dt seconds (softctl_ekf_data.h: the lag, dead time and
 * process noise are discretised for it): softctl_ekf_step with this tick's measurements,
 * then (with the estimate) the controller step, then softctl_ekf_set_command with the
 * command sent.
 * The struct is a few kB to tens of kB (softctl_ekf_sizeof()); static or global is safest.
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

/* return codes of softctl_ekf_set_command and softctl_ekf_step */
#define SOFTCTL_EKF_OK 0
#define SOFTCTL_EKF_E_INPUT (-1)   /* a NULL argument, or a NaN/inf command: the filter is unchanged */

#define SOFTCTL_EKF_NXS (SOFTCTL_EKF_NP + 1 + SOFTCTL_EKF_REST + SOFTCTL_EKF_NPAR)   /* state size */
#define SOFTCTL_EKF_NH (SOFTCTL_EKF_NL + 2 * SOFTCTL_EKF_NI)      /* pose rows of the model */
#define SOFTCTL_EKF_NZ (SOFTCTL_EKF_NP + SOFTCTL_EKF_NH + 3 * SOFTCTL_EKF_TIP)   /* largest measurement */
/* sensors of the innovation gate, in this order: the NP pressure channels (by channel), the NL
   length encoders, the NI IMU pairs, the tip tracker (index of softctl_ekf_estimate.accepted) */
#define SOFTCTL_EKF_NSLOT (SOFTCTL_EKF_NP + SOFTCTL_EKF_NL + SOFTCTL_EKF_NI + SOFTCTL_EKF_TIP)

#if SOFTCTL_EKF_GENERAL
typedef struct {
    const softctl_real *pressures;            /* SOFTCTL_EKF_NP measured pressures, Pa, or NULL (only
                                                 the channels of softctl_ekf_channels are read) */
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
    const softctl_real *pressures; /* SOFTCTL_EKF_NP measured pressures, Pa, or NULL (only the
                                      channels of softctl_ekf_channels are read) */
    int has_length, has_imu;       /* 1: length, or the pair alpha, beta, is a fresh value */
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
    int dim_valid;                          /* valid, fresh values collected (rows), before the gate */
#if SOFTCTL_EKF_GENERAL
    softctl_real params[SOFTCTL_EKF_NPAR_1];     /* the parameter states, SI (index list above) */
    softctl_real params_std[SOFTCTL_EKF_NPAR_1]; /* their standard deviations */
#endif
    int accepted[SOFTCTL_EKF_NSLOT];        /* 1: that sensor's value was used in this step's update
                                               (0: absent, rejected or gated); index: SOFTCTL_EKF_NSLOT.
                                               Pass only accepted pose values on to the controller */
} softctl_ekf_estimate;

typedef struct {
    softctl_real x[SOFTCTL_EKF_NXS];
    softctl_real P[SOFTCTL_EKF_NXS * SOFTCTL_EKF_NXS];
    softctl_real queue[(SOFTCTL_EKF_DEAD + 2) * SOFTCTL_EKF_NP];
    int n_queue;
    softctl_real command[SOFTCTL_EKF_NP];
    int has_command, initialised;
    long steps, updates, rejected_pressure, rejected_length, rejected_imu, rejected_tip;
    long gated[4], reopened[4];               /* per kind: pressure, length, IMU, tip */
    int streak[SOFTCTL_EKF_NSLOT];            /* readings gated in a row, per sensor (patience + 1: believed) */
    int seen[SOFTCTL_EKF_NSLOT];              /* 1: a reading of that sensor was used (gated from then on) */
    int slot[SOFTCTL_EKF_NZ], keep[SOFTCTL_EKF_NZ];
    softctl_real yc[SOFTCTL_EKF_NZ];          /* the gate's S^-1 (z - hx) */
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

/* Start state: the exported initial state (payload, parameters) and covariances. The
   first step takes its pressures from the command (if one was set) and the valid
   measured pressures. */
void softctl_ekf_init(softctl_ekf *e);

/* The command (SOFTCTL_EKF_NP values, Pa) sent to the valves for the coming step.
   Returns SOFTCTL_EKF_OK, or SOFTCTL_EKF_E_INPUT (e or u NULL, a NaN/inf value: the
   command is not queued and the previous one stays in force). */
int softctl_ekf_set_command(softctl_ekf *e, const softctl_real *u);

/* Predict with the command (without one yet, the pressures are a random walk), update
   with the flagged measurements of y (a value rejected is skipped and counted; with no
   value left the step only predicts: out->dim_z 0, out->nis NaN); out may be NULL.
   Returns SOFTCTL_EKF_OK, or SOFTCTL_EKF_E_INPUT (e or y NULL: nothing changed). */
int softctl_ekf_step(softctl_ekf *e, const softctl_ekf_meas *y, softctl_ekf_estimate *out);

/* Counters into c[6]: steps, updates, rejected pressure, length, IMU and tip values (NaN/inf or
   out of range). */
void softctl_ekf_counters(const softctl_ekf *e, long *c);

/* Innovation-gate counters into c[8]: readings gated (pressure, length, IMU, tip), then readings
   used after softctl_ekf_gate_patience gated ones in a row (the covariance re-opened), same order. */
void softctl_ekf_gate_counters(const softctl_ekf *e, long *c);

/* bytes of softctl_ekf */
int softctl_ekf_sizeof(void);

#ifdef __cplusplus
}
#endif
#endif
