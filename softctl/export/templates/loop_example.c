/* softctl generated: a plain-C real-time loop for a Linux board (e.g. a Raspberry Pi).
 *
 *   ./loop_example [seconds] [--rt] [--rate HZ]
 *
 * Every tick (default: the exported controller's rate, e.g. 1 kHz for
 * `softctl export c ... --rate 1000`; on absolute times with clock_nanosleep, so that a late
 * step does not shift the grid): read the pressures, (EKF step,) MPC step, write the
 * command. The pressures here come from a simulated first-order lag; on a board,
 * replace read_pressures() and write_pressures() with its I/O (ADC, SPI DAC, ...) and
 * keep your pressure limits and a watchdog between the controller and the valves.
 * --rt asks for SCHED_FIFO and locked memory (needs the privilege). Prints the deadline
 * misses (a step that ended after its next tick) and the period p50/p99.
 */
#define _GNU_SOURCE
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <sched.h>
#include <sys/mman.h>

#include "softctl_mpc.h"
#include "softctl_features.h"
#include "softctl_demo_ref.h"
#include "softctl_mpc_data.h"
#if SOFTCTL_WITH_EKF
#include "softctl_ekf.h"
#endif

static softctl_real plant_p[SOFTCTL_NX];

static void read_pressures(softctl_real *p) { memcpy(p, plant_p, sizeof(plant_p)); }

static void write_pressures(const softctl_real *u, double dt) {
    /* simulated valve + bellows: first-order lag, tau = 0.1 s */
    double a = exp(-dt / 0.1);
    int c;
    for (c = 0; c < SOFTCTL_NX; c++) plant_p[c] = (softctl_real)(a * plant_p[c] + (1 - a) * u[c]);
}

static void reference(double t, double period, softctl_real *ref) {
    int k, i;
    for (k = 0; k < SOFTCTL_N; k++) {
        double s = fmod((t + (k + 1) * softctl_dt) / period, 1.0) * SOFTCTL_DEMO_M;
        int j = (int)s;
        double w = s - j;
        int j1 = (j + 1) % SOFTCTL_DEMO_M;
        for (i = 0; i < 3; i++)
            ref[k * 3 + i] = (softctl_real)((1 - w) * softctl_demo_ref[j * 3 + i] + w * softctl_demo_ref[j1 * 3 + i]);
    }
}

static double ts(const struct timespec *t) { return t->tv_sec + 1e-9 * t->tv_nsec; }

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* a finite number above 0 in text, whole */
static int positive(const char *text, double *v) {
    char *end;
    double x = strtod(text, &end);
    if (end == text || *end != '\0' || !(x > 0) || !isfinite(x)) return 0;
    *v = x;
    return 1;
}

static int usage(const char *prog, const char *why) {
    fprintf(stderr, "%s: %s\nusage: %s [seconds] [--rt] [--rate HZ]\n", prog, why, prog);
    return 2;
}



int main(int argc, char **argv) {
    static softctl_mpc mpc;
    double seconds = 5.0, rate = 1.0 / softctl_dt, dt, period_ref = 10.0;
    int rt = 0, i, misses = 0;
    long steps, k;
    double *periods;
    struct timespec next, now, prev;
    softctl_real x[SOFTCTL_NX], ref[SOFTCTL_N * 3], u[SOFTCTL_NX];
    for (i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--rt")) rt = 1;
        else if (!strcmp(argv[i], "--rate") && i + 1 < argc) {
            if (!positive(argv[++i], &rate)) return usage(argv[0], "--rate needs a rate in Hz above 0");
        } else if (!positive(argv[i], &seconds)) return usage(argv[0], "the duration must be seconds above 0");
    }
    dt = 1.0 / rate;
    steps = (long)(seconds * rate);
    if (!(seconds * rate < 1e9) || steps < 2)   /* the period statistics need two periods */
        return usage(argv[0], "seconds * rate must give 2 to 1e9 steps");
    if (fabs(dt - softctl_dt) > 1e-12)
        fprintf(stderr, "note: loop period %g s, the controller was exported for %g s\n", dt, (double)softctl_dt);
    if (rt) {
        struct sched_param sp;
        sp.sched_priority = 80;
        if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0) perror("SCHED_FIFO");
        if (mlockall(MCL_CURRENT | MCL_FUTURE) != 0) perror("mlockall");
    }
    if (softctl_mpc_init(&mpc, NULL) != SOFTCTL_OK) {
        fprintf(stderr, "softctl_mpc_init failed\n");
        return 1;
    }
#if SOFTCTL_WITH_EKF
    static softctl_ekf ekf;
    softctl_ekf_init(&ekf);
#endif
    periods = calloc((size_t)steps, sizeof(double));
    if (periods == NULL) {
        fprintf(stderr, "no memory for %ld periods\n", steps);
        softctl_mpc_free(&mpc);
        return 1;
    }
    clock_gettime(CLOCK_MONOTONIC, &next);
    prev = next;
    for (k = 0; k < steps; k++) {
        softctl_real payload = 0;
        clock_gettime(CLOCK_MONOTONIC, &now);
        periods[k] = ts(&now) - ts(&prev);
        prev = now;
        read_pressures(x);
#if SOFTCTL_WITH_EKF
        {
            softctl_ekf_meas y;
            softctl_ekf_estimate est;
            memset(&y, 0, sizeof(y));
            y.pressures = x;
            softctl_ekf_step(&ekf, &y, &est);
            memcpy(x, est.pressures, sizeof(x));
            payload = est.payload;
        }
#endif
        reference(k * dt, period_ref, ref);
        softctl_mpc_step(&mpc, x, payload, ref, NULL, u, NULL);
        write_pressures(u, dt);
#if SOFTCTL_WITH_EKF
        softctl_ekf_set_command(&ekf, u);
#endif
        next.tv_nsec += (long)(dt * 1e9);
        while (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec += 1; }
        clock_gettime(CLOCK_MONOTONIC, &now);
        if (ts(&now) > ts(&next)) {
            misses++;
            /* skip the ticks already missed: keep the grid, do not run late steps in a burst */
            while (ts(&next) < ts(&now)) {
                next.tv_nsec += (long)(dt * 1e9);
                while (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec += 1; }
            }
        }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
    }
    qsort(periods + 1, (size_t)(steps - 1), sizeof(double), cmp);
    printf("steps %ld at %g Hz: deadline misses %d (%.3f %%), period p50 %.1f us, p99 %.1f us, max %.1f us\n",
           steps, rate, misses, 100.0 * misses / steps, 1e6 * periods[1 + (steps - 1) / 2],
           1e6 * periods[1 + (long)(0.99 * (steps - 2))], 1e6 * periods[steps - 1]);
    free(periods);
    softctl_mpc_free(&mpc);
    return 0;
}
