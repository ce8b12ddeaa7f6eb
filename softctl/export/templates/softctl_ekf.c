/* softctl generated payload EKF step: see softctl_ekf.h. Mirrors the lean path of
   softctl.estimation.ekf.PayloadEKF (predict, collect, _lean_update, projection). */
#include <math.h>
#include <string.h>

#include "softctl_ekf.h"
#include "softctl_ekf_data.h"
#include "softctl_model.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define NP SOFTCTL_EKF_NP
#define NXS SOFTCTL_EKF_NXS
#define NL SOFTCTL_EKF_NL
#define NI SOFTCTL_EKF_NI
#define NH SOFTCTL_EKF_NH
#define IM SOFTCTL_EKF_NP   /* index of the payload */
#define IREST (SOFTCTL_EKF_NP + 1)   /* index of the rest-length drift (SOFTCTL_EKF_REST) */
#define IPAR (SOFTCTL_EKF_NP + 1 + SOFTCTL_EKF_REST)   /* index of the first parameter state */
#define NSLOT SOFTCTL_EKF_NSLOT
/* gate slot of each sensor: the pressure channels, the length encoders, the IMUs, the tip */
#define SLOT_L (SOFTCTL_EKF_NP)
#define SLOT_I (SOFTCTL_EKF_NP + SOFTCTL_EKF_NL)
#define SLOT_T (SOFTCTL_EKF_NP + SOFTCTL_EKF_NL + SOFTCTL_EKF_NI)

/* the measurement's fields: arrays in the general layout, scalars in the single one */
#if SOFTCTL_EKF_GENERAL
#define HAS_L(y, i) ((y)->has_length[i])
#define LEN(y, i) ((y)->length[i])
#define HAS_B(y, i) ((y)->has_imu[i])
#define ALPHA(y, i) ((y)->alpha[i])
#define BETA(y, i) ((y)->beta[i])
#else
#define HAS_L(y, i) ((y)->has_length)
#define LEN(y, i) ((y)->length)
#define HAS_B(y, i) ((y)->has_imu)
#define ALPHA(y, i) ((y)->alpha)
#define BETA(y, i) ((y)->beta)
#endif

void softctl_ekf_init(softctl_ekf *e) {
    int i;
    if (e == NULL) return;
    memset(e, 0, sizeof(*e));
    for (i = 0; i < NXS; i++) {
        e->x[i] = softctl_ekf_x0[i];
        e->P[i * NXS + i] = softctl_ekf_p0[i];
    }
}

void softctl_ekf_counters(const softctl_ekf *e, long *c) {
    c[0] = e->steps;
    c[1] = e->updates;
    c[2] = e->rejected_pressure;
    c[3] = e->rejected_length;
    c[4] = e->rejected_imu;
    c[5] = e->rejected_tip;
}

void softctl_ekf_gate_counters(const softctl_ekf *e, long *c) {
    int k;
    for (k = 0; k < 4; k++) {
        c[k] = e->gated[k];
        c[4 + k] = e->reopened[k];
    }
}

int softctl_ekf_sizeof(void) { return (int)sizeof(softctl_ekf); }

/* kind of a gate slot: 0 pressure, 1 length, 2 IMU, 3 tip (the counters' order) */
static int slot_kind(int s) {
    return s < SLOT_L ? 0 : s < SLOT_I ? 1 : s < SLOT_T ? 2 : 3;
}

int softctl_ekf_set_command(softctl_ekf *e, const softctl_real *u) {
    int c, d = SOFTCTL_EKF_DEAD, cap = SOFTCTL_EKF_DEAD + 2;
    const softctl_real *nw, *od;
    if (e == NULL || u == NULL) return SOFTCTL_EKF_E_INPUT;
    for (c = 0; c < NP; c++)
        if (!isfinite(u[c])) return SOFTCTL_EKF_E_INPUT;
    if (e->n_queue == cap) {   /* keep the commands sent d and d + 1 steps ago */
        memmove(e->queue, e->queue + NP, (size_t)(cap - 1) * NP * sizeof(softctl_real));
        e->n_queue -= 1;
    }
    memcpy(e->queue + e->n_queue * NP, u, NP * sizeof(softctl_real));
    e->n_queue += 1;
    nw = e->n_queue > d ? e->queue + (e->n_queue - 1 - d) * NP : e->queue;
    od = e->n_queue > d + 1 ? e->queue + (e->n_queue - 2 - d) * NP : e->queue;
    for (c = 0; c < NP; c++)
        e->command[c] = softctl_ekf_w_old == 0 ? nw[c]
                        : softctl_ekf_w_old * od[c] + (1 - softctl_ekf_w_old) * nw[c];
    e->has_command = 1;
    return SOFTCTL_EKF_OK;
}

/* d x d inverse by Gauss-Jordan with partial pivoting (S is SPD and small) */
static int invert(const softctl_real *S, softctl_real *Si, softctl_real *tmp, int d) {
    int i, j, k, p;
    for (i = 0; i < d; i++)
        for (j = 0; j < d; j++) {
            tmp[i * d + j] = S[i * d + j];
            Si[i * d + j] = i == j;
        }
    for (k = 0; k < d; k++) {
        softctl_real best = fabs(tmp[k * d + k]), piv;
        p = k;
        for (i = k + 1; i < d; i++)
            if (fabs(tmp[i * d + k]) > best) { best = fabs(tmp[i * d + k]); p = i; }
        if (best == 0) return -1;
        if (p != k)
            for (j = 0; j < d; j++) {
                softctl_real t = tmp[k * d + j]; tmp[k * d + j] = tmp[p * d + j]; tmp[p * d + j] = t;
                t = Si[k * d + j]; Si[k * d + j] = Si[p * d + j]; Si[p * d + j] = t;
            }
        piv = tmp[k * d + k];
        for (j = 0; j < d; j++) { tmp[k * d + j] /= piv; Si[k * d + j] /= piv; }
        for (i = 0; i < d; i++) {
            softctl_real f;
            if (i == k) continue;
            f = tmp[i * d + k];
            if (f == 0) continue;
            for (j = 0; j < d; j++) { tmp[i * d + j] -= f * tmp[k * d + j]; Si[i * d + j] -= f * Si[k * d + j]; }
        }
    }
    return 0;
}

/* R of the d rows collected: diagonal but for the 2 x 2 block of each IMU pair */
static void build_r(softctl_ekf *e, int d) {
    int i, k;
    for (i = 0; i < d; i++) {
        for (k = 0; k < d; k++) e->R[i * d + k] = 0;
        e->R[i * d + i] = e->rdiag[i];
    }
    for (i = 0; i + 1 < d; i++)
        if (e->roff[i] != 0) e->R[i * d + i + 1] = e->R[(i + 1) * d + i] = e->roff[i];
}

/* PHt = P H' (NXS x d); S = H PHt + R */
static void build_s(softctl_ekf *e, int d) {
    int i, j, k;
    const softctl_real *P = e->P;
    for (i = 0; i < NXS; i++)
        for (k = 0; k < d; k++) {
            softctl_real s = 0;
            for (j = 0; j < NXS; j++) s += P[i * NXS + j] * e->H[k * NXS + j];
            e->PHt[i * d + k] = s;
        }
    for (i = 0; i < d; i++)
        for (k = 0; k < d; k++) {
            softctl_real s = e->R[i * d + k];
            for (j = 0; j < NXS; j++) s += e->H[i * NXS + j] * e->PHt[j * d + k];
            e->S[i * d + k] = s;
        }
}

/* The innovation gate (softctl.estimation.ekf, module docstring) on the d rows collected
   (PHt, S built). Each sensor of a gated kind (softctl_ekf_gate_kind) is tested given all the
   other rows: with Si = S^-1 and w = Si (z - hx), its NIS is w_u' ((Si)_uu)^-1 w_u over its
   rows u. A sensor's first reading passes; later, one whose NIS exceeds
   softctl_ekf_gate[its rows] is dropped and counted, unless it was gated
   softctl_ekf_gate_patience times in a row: then it is used until a reading passes again, and
   on the first of those the variances of the slow states it sees (a pressure sensor: its
   channel) are raised to at least their initial ones. Returns the rows left (compacted in
   place; R, PHt and S rebuilt when anything changed). */
static int gate(softctl_ekf *e, int d) {
    int i, k, r, j, p, u, changed = 0, n = 0, nb = 0;
    int ib[SOFTCTL_EKF_NZ];
    softctl_real blk[9], bin[9], tmp[9];
    for (r = 0; r < d; r++) {
        e->keep[r] = 1;
        if (softctl_ekf_gate_kind[slot_kind(e->slot[r])]) ib[nb++] = r;
    }
    if (nb == 0) return d;
    if (invert(e->S, e->Si, e->R, d) != 0) return d;   /* R (d x d, built into S): the work space */
    for (p = 0; p < d; p++) {
        softctl_real s = 0;
        for (k = 0; k < d; k++) s += e->Si[p * d + k] * (e->z[k] - e->hx[k]);
        e->yc[p] = s;
    }
    for (i = 0; i < nb; i = u) {
        int sl = e->slot[ib[i]], kind = slot_kind(sl), rows;
        softctl_real nis = 0;
        for (u = i; u < nb && e->slot[ib[u]] == sl; u++) {}
        rows = u - i;
        if (rows == 1) {
            nis = e->yc[ib[i]] * e->yc[ib[i]] / e->Si[ib[i] * d + ib[i]];
        } else {
            for (r = 0; r < rows; r++)
                for (k = 0; k < rows; k++) blk[r * rows + k] = e->Si[ib[i + r] * d + ib[i + k]];
            if (invert(blk, bin, tmp, rows) != 0) nis = INFINITY;
            else
                for (r = 0; r < rows; r++)
                    for (k = 0; k < rows; k++) nis += e->yc[ib[i + r]] * bin[r * rows + k] * e->yc[ib[i + k]];
        }
        if (!e->seen[sl] || !(nis > softctl_ekf_gate[rows])) {   /* a sensor's first reading: no gate */
            e->seen[sl] = 1;
            e->streak[sl] = 0;
        } else if (e->streak[sl] >= softctl_ekf_gate_patience) {
            /* believed until a reading passes again; on the first, re-open the slow states */
            if (e->streak[sl] == softctl_ekf_gate_patience) {
                e->streak[sl] += 1;
                e->reopened[kind] += 1;
                for (j = kind == 0 ? 0 : NP; j < NXS; j++) {
                    int seen = 0;
                    for (r = i; r < u; r++) seen |= e->H[ib[r] * NXS + j] != 0;
                    if (seen && e->P[j * NXS + j] < softctl_ekf_p0[j]) e->P[j * NXS + j] = softctl_ekf_p0[j];
                }
                changed = 1;
            }
        } else {
            e->streak[sl] += 1;
            e->gated[kind] += 1;
            for (r = i; r < u; r++) e->keep[ib[r]] = 0;
            changed = 1;
        }
    }
    if (!changed) return d;
    for (i = 0; i < d; i++) {
        if (!e->keep[i]) continue;
        if (n != i) {
            e->z[n] = e->z[i];
            e->hx[n] = e->hx[i];
            e->rdiag[n] = e->rdiag[i];
            e->roff[n] = e->roff[i];
            e->slot[n] = e->slot[i];
            memmove(e->H + n * NXS, e->H + i * NXS, NXS * sizeof(softctl_real));
        }
        n++;
    }
    if (n > 0) {
        build_r(e, n);
        build_s(e, n);
    }
    return n;
}

/* the pose rows h (every length, then every IMU's bend vector; the lengths alone when
   full == 0) and their Jacobian, column-major (rows x NXS), from the CasADi code */
static void model(softctl_ekf *e, int full) {
    e->c_arg[0] = e->x;
    e->c_res[0] = e->hm;
    e->c_res[1] = e->Jm;
    if (full) softctl_ekf_h(e->c_arg, e->c_res, e->c_iw, e->c_w, 0);
    else softctl_ekf_hl(e->c_arg, e->c_res, e->c_iw, e->c_w, 0);
}

#if SOFTCTL_EKF_TIP
static void model_tip(softctl_ekf *e) {
    e->c_arg[0] = e->x;
    e->c_res[0] = e->ht;
    e->c_res[1] = e->Jt;
    softctl_ekf_ht(e->c_arg, e->c_res, e->c_iw, e->c_w, 0);
}
#endif

int softctl_ekf_step(softctl_ekf *e, const softctl_ekf_meas *y, softctl_ekf_estimate *out) {
    int i, j, k, c, d = 0, nl_ok = 0, ni_ok = 0, has_t = 0;
    int lrow[NL + 1], brow[NI + 1];
    softctl_real lval[NL + 1], ba[NI + 1], bb[NI + 1], nis = NAN;
    softctl_real *P, *x;
    if (e == NULL || y == NULL) return SOFTCTL_EKF_E_INPUT;
    P = e->P;
    x = e->x;
    e->steps += 1;
    if (!e->initialised) {
        for (c = 0; c < NP; c++) x[c] = e->has_command ? e->command[c] : 0;
        if (y->pressures != NULL)
            for (i = 0; i < SOFTCTL_EKF_NCH; i++) {
                softctl_real v = y->pressures[softctl_ekf_channels[i]];
                if (isfinite(v) && v >= softctl_ekf_p_lo && v <= softctl_ekf_p_hi)
                    x[softctl_ekf_channels[i]] = v;
            }
        e->initialised = 1;
    } else {
        if (e->has_command) {
            for (c = 0; c < NP; c++) x[c] = softctl_ekf_a * x[c] + (1 - softctl_ekf_a) * e->command[c];
            for (i = 0; i < NXS; i++)
                for (j = 0; j < NXS; j++) P[i * NXS + j] *= softctl_ekf_f[i] * softctl_ekf_f[j];
        }
        for (i = 0; i < NXS; i++) P[i * NXS + i] += softctl_ekf_q[i];
    }
    /* collect, in the Python order: pressures of the sensed channels, then the lengths,
       then the IMU bend vectors, then the tip; each flagged value checked on its own */
    memset(e->H, 0, sizeof(e->H));
    if (y->pressures != NULL)
        for (i = 0; i < SOFTCTL_EKF_NCH; i++) {
            int ch = softctl_ekf_channels[i];
            softctl_real v = y->pressures[ch];
            if (!(v >= softctl_ekf_p_lo && v <= softctl_ekf_p_hi)) {   /* NaN too */
                e->rejected_pressure += 1;
                continue;
            }
            e->z[d] = v;
            e->hx[d] = x[ch];
            e->H[d * NXS + ch] = 1;
            e->rdiag[d] = softctl_ekf_pressure_var;
            e->roff[d] = 0;
            e->slot[d] = ch;
            d++;
        }
    if (SOFTCTL_EKF_USE_LENGTH)
        for (i = 0; i < NL; i++) {
            softctl_real v;
            if (!HAS_L(y, i)) continue;
            v = LEN(y, i);
            if (!(v >= softctl_ekf_l_lo && v <= softctl_ekf_l_hi)) e->rejected_length += 1;   /* NaN too */
            else { lrow[nl_ok] = i; lval[nl_ok] = v; nl_ok++; }
        }
    if (SOFTCTL_EKF_USE_IMU)
        for (i = 0; i < NI; i++) {
            softctl_real a, b;
            if (!HAS_B(y, i)) continue;
            a = ALPHA(y, i);
            b = BETA(y, i);
            if (!(isfinite(a) && isfinite(b)) || !(a >= 0 && a <= (softctl_real)M_PI)) e->rejected_imu += 1;
            else { brow[ni_ok] = NL + 2 * i; ba[ni_ok] = a; bb[ni_ok] = b; ni_ok++; }
        }
#if SOFTCTL_EKF_TIP
    if (y->has_tip) {
        if (!(isfinite(y->tip[0]) && isfinite(y->tip[1]) && isfinite(y->tip[2]))) e->rejected_tip += 1;
        else has_t = 1;
    }
#endif
    if (nl_ok || ni_ok) {
        int rows = ni_ok ? NH : NL;   /* rows of the function evaluated */
        model(e, ni_ok > 0);
        for (k = 0; k < nl_ok; k++) {
            int r = lrow[k];
            e->z[d] = lval[k];
            e->hx[d] = e->hm[r];
            for (j = 0; j < NXS; j++) e->H[d * NXS + j] = e->Jm[j * rows + r];
            e->rdiag[d] = softctl_ekf_length_var;
            e->roff[d] = 0;
            e->slot[d] = SLOT_L + r;
            d++;
        }
        for (k = 0; k < ni_ok; k++) {
            /* the bend vector alpha (cos beta, sin beta): beta is undefined when straight;
               sigma_alpha radially, max(alpha sigma_beta, sigma_alpha) tangentially */
            int r = brow[k];
            softctl_real za = ba[k], cb = (softctl_real)cos(bb[k]), sb = (softctl_real)sin(bb[k]);
            softctl_real sr2 = softctl_ekf_alpha_noise * softctl_ekf_alpha_noise;
            softctl_real st = za * softctl_ekf_beta_noise > softctl_ekf_alpha_noise ? za * softctl_ekf_beta_noise
                                                                                    : softctl_ekf_alpha_noise;
            softctl_real st2 = st * st;
            e->z[d] = za * cb;
            e->z[d + 1] = za * sb;
            e->hx[d] = e->hm[r];
            e->hx[d + 1] = e->hm[r + 1];
            for (j = 0; j < NXS; j++) {
                e->H[d * NXS + j] = e->Jm[j * rows + r];
                e->H[(d + 1) * NXS + j] = e->Jm[j * rows + r + 1];
            }
            e->rdiag[d] = sr2 * cb * cb + st2 * sb * sb;
            e->rdiag[d + 1] = sr2 * sb * sb + st2 * cb * cb;
            e->roff[d] = (sr2 - st2) * cb * sb;
            e->roff[d + 1] = 0;
            e->slot[d] = e->slot[d + 1] = SLOT_I + (r - NL) / 2;
            d += 2;
        }
    }
#if SOFTCTL_EKF_TIP
    if (has_t) {
        model_tip(e);
        for (k = 0; k < 3; k++) {
            e->z[d] = y->tip[k];
            e->hx[d] = e->ht[k];
            for (j = 0; j < NXS; j++) e->H[d * NXS + j] = e->Jt[j * 3 + k];
            e->rdiag[d] = softctl_ekf_tip_var;
            e->roff[d] = 0;
            e->slot[d] = SLOT_T;
            d++;
        }
    }
#endif
    (void)has_t;
    if (out)
        for (k = 0; k < NSLOT; k++) out->accepted[k] = 0;
    if (out) out->dim_valid = d;
    if (d > 0) {
        build_r(e, d);
        build_s(e, d);   /* PHt = P H', S = H PHt + R */
        d = gate(e, d);
    }
    if (d > 0) {
        softctl_real yv[SOFTCTL_EKF_NZ];
        /* K = PHt S^-1 */
        if (invert(e->S, e->Si, e->R, d) == 0) {   /* R is in S: its d x d the work space */
            for (i = 0; i < NXS; i++)
                for (k = 0; k < d; k++) {
                    softctl_real s = 0;
                    for (j = 0; j < d; j++) s += e->PHt[i * d + j] * e->Si[j * d + k];
                    e->K[i * d + k] = s;
                }
            for (k = 0; k < d; k++) yv[k] = e->z[k] - e->hx[k];
            nis = 0;
            for (i = 0; i < d; i++)
                for (k = 0; k < d; k++) nis += yv[i] * e->Si[i * d + k] * yv[k];
            for (i = 0; i < NXS; i++) {
                softctl_real s = 0;
                for (k = 0; k < d; k++) s += e->K[i * d + k] * yv[k];
                x[i] += s;
            }
            for (i = 0; i < NXS; i++)
                for (j = 0; j < NXS; j++) {
                    softctl_real s = 0;
                    for (k = 0; k < d; k++) s += e->K[i * d + k] * e->PHt[j * d + k];
                    P[i * NXS + j] -= s;
                }
            for (i = 0; i < NXS; i++)
                for (j = i + 1; j < NXS; j++) {
                    softctl_real s = (softctl_real)0.5 * (P[i * NXS + j] + P[j * NXS + i]);
                    P[i * NXS + j] = P[j * NXS + i] = s;
                }
            if (x[IM] < 0) {   /* estimate projection onto m = 0 */
                softctl_real r = x[IM] / P[IM * NXS + IM];
                for (i = 0; i < NXS; i++) x[i] -= P[i * NXS + IM] * r;
                x[IM] = 0;
            }
            e->updates += 1;
            if (out)
                for (k = 0; k < d; k++) out->accepted[e->slot[k]] = 1;
        }
    }
    if (out) {
        for (c = 0; c < NP; c++) out->pressures[c] = x[c];
        out->payload = x[IM] > 0 ? x[IM] : 0;
        out->payload_std = (softctl_real)sqrt(P[IM * NXS + IM] > 0 ? P[IM * NXS + IM] : 0);
        out->rest_length_offset = SOFTCTL_EKF_REST ? x[IREST] : 0;
        out->nis = nis;
        out->dim_z = d;
#if SOFTCTL_EKF_GENERAL
        for (k = 0; k < SOFTCTL_EKF_NPAR; k++) {
            softctl_real v = P[(IPAR + k) * NXS + IPAR + k];
            out->params[k] = x[IPAR + k];
            out->params_std[k] = (softctl_real)sqrt(v > 0 ? v : 0);
        }
#endif
    }
    return SOFTCTL_EKF_OK;
}
