/* softctl generated: time per MPC step (and EKF step) on this machine.
 *
 *   ./bench_step [steps]
 *
 * Closed loop on a simulated first-order pressure lag (tau 0.1 s) tracking the demo
 * reference from rest; prints median, p99 and max of the wall-clock time of each
 * softctl_mpc_step (and softctl_ekf_step, with every sensor it was exported with) call,
 * in microseconds.
 */
#define _GNU_SOURCE
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "softctl_mpc.h"
#include "softctl_features.h"
#include "softctl_demo_ref.h"
#include "softctl_mpc_data.h"
#if SOFTCTL_WITH_EKF
#include "softctl_ekf.h"
#include "softctl_ekf_data.h"
#endif



static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + 1e-9 * t.tv_nsec;
}

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static void report(const char *name, double *t, long n) {
    qsort(t, (size_t)n, sizeof(double), cmp);
    printf("%s: median %.2f us, p99 %.2f us, max %.2f us (%ld steps)\n", name, 1e6 * t[n / 2],
           1e6 * t[(long)(0.99 * (n - 1))], 1e6 * t[n - 1], n);
}

int main(int argc, char **argv) {
    static softctl_mpc mpc;
    long steps = 2000, k;
    double *tm, *te = NULL, a = exp(-softctl_dt / 0.1), period = 10.0;
    softctl_real x[SOFTCTL_NX], ref[SOFTCTL_N * 3], u[SOFTCTL_NX];
    int c, j, i;
#if SOFTCTL_WITH_EKF
    int ekf_rows = 0;
#endif
    if (argc > 1) {
        char *end;
        steps = strtol(argv[1], &end, 10);
        if (end == argv[1] || *end != '\0' || steps < 1 || steps > 100000000L) {
            fprintf(stderr, "%s: steps must be a whole number from 1 to 1e8\nusage: %s [steps]\n", argv[0], argv[0]);
            return 2;
        }
    }
    tm = calloc((size_t)steps, sizeof(double));
#if SOFTCTL_WITH_EKF
    static softctl_ekf ekf;
    te = calloc((size_t)steps, sizeof(double));
    softctl_ekf_init(&ekf);
#endif
    if (tm == NULL || (SOFTCTL_WITH_EKF && te == NULL)) {
        fprintf(stderr, "no memory for %ld step times\n", steps);
        free(tm);
        free(te);
        return 1;
    }
    memset(x, 0, sizeof(x));
    if (softctl_mpc_init(&mpc, NULL) != SOFTCTL_OK) {
        fprintf(stderr, "softctl_mpc_init failed\n");
        free(tm);
        free(te);
        return 1;
    }
    for (k = 0; k < steps; k++) {
        double t0;
        softctl_real payload = 0, xe[SOFTCTL_NX];
        memcpy(xe, x, sizeof(x));
#if SOFTCTL_WITH_EKF
        {
            /* every sensor the EKF was exported with, so that its measurement model is
               evaluated as on a rig: constant readings (mid-range lengths, a straight
               bend, a tip on the axis), for its time, not its estimate; the MPC step
               below gets no payload */
            softctl_ekf_meas y;
            softctl_ekf_estimate est;
            const softctl_real l_mid = (softctl_ekf_l_lo + softctl_ekf_l_hi) / 2;
            memset(&y, 0, sizeof(y));
            y.pressures = x;
#if SOFTCTL_EKF_GENERAL
            for (i = 0; i < SOFTCTL_EKF_NL; i++) { y.has_length[i] = SOFTCTL_EKF_USE_LENGTH; y.length[i] = l_mid; }
            for (i = 0; i < SOFTCTL_EKF_NI; i++) y.has_imu[i] = SOFTCTL_EKF_USE_IMU;
            y.has_tip = SOFTCTL_EKF_TIP;
            y.tip[2] = l_mid;
#else
            y.has_length = SOFTCTL_EKF_USE_LENGTH;
            y.length = l_mid;
            y.has_imu = SOFTCTL_EKF_USE_IMU;
#endif
            t0 = now();
            softctl_ekf_step(&ekf, &y, &est);
            te[k] = now() - t0;
            ekf_rows = est.dim_valid;   /* the rows given to the step, before its gate */
        }
#endif
        for (j = 0; j < SOFTCTL_N; j++) {
            double s = fmod((k + j + 1) * softctl_dt / period, 1.0) * SOFTCTL_DEMO_M;
            int m0 = (int)s, m1 = (m0 + 1) % SOFTCTL_DEMO_M;
            double w = s - m0;
            for (i = 0; i < 3; i++)
                ref[j * 3 + i] = (softctl_real)((1 - w) * softctl_demo_ref[m0 * 3 + i] + w * softctl_demo_ref[m1 * 3 + i]);
        }
        t0 = now();
        softctl_mpc_step(&mpc, xe, payload, ref, NULL, u, NULL);
        tm[k] = now() - t0;
        for (c = 0; c < SOFTCTL_NX; c++) x[c] = (softctl_real)(a * x[c] + (1 - a) * u[c]);
#if SOFTCTL_WITH_EKF
        softctl_ekf_set_command(&ekf, u);
#endif
    }
    report("mpc step", tm, steps);
#if SOFTCTL_WITH_EKF
    {
        /* the constant readings disagree with the model as the pressures move: say how many the
           innovation gate held back (those steps update on the pressures alone) */
        long g[8];
        softctl_ekf_gate_counters(&ekf, g);
        printf("ekf step: %d measurement rows (pressures and every sensor it was exported with); "
               "readings gated %ld, re-opened %ld\n", ekf_rows, g[0] + g[1] + g[2] + g[3], g[4] + g[5] + g[6] + g[7]);
    }
    report("ekf step", te, steps);
#endif
    free(tm);
    free(te);
    softctl_mpc_free(&mpc);
    return 0;
}
