/* softctl generated MPC step: see softctl_mpc.h. The data tables (softctl_mpc_data.c)
   and the model (softctl_model.c) are generated for one model; this file is the same
   for every model. It mirrors softctl.control.mpc.RTIController (qp_solver="daqp")
   operation for operation, so that the two give the same commands, with two departures
   in how the QPs are solved: the limit-free QP's unconstrained minimiser is tested here before
   DAQP is called (unconstrained_minimiser), where Python's DAQP, warm-started, may first
   drop rows to reach the same solution (so qp_iterations can be 1 here where Python's
   is more); and when rows are active, and for the soft-limit QP, DAQP solves the
   least-distance problem formed from that minimiser's factorisation (ldp_solve) instead
   of factorising the QP again. The solution is the same (the QP is strictly convex),
   from the same warm start. */
#include <math.h>
#include <string.h>

#include "softctl_mpc.h"
#include "softctl_mpc_data.h"
#include "softctl_model.h"
#include "daqp/include/api.h"
#include "daqp/include/constants.h"
#include "daqp/include/utils.h"

#define NX SOFTCTL_NX
#define NH SOFTCTL_N
#define KK SOFTCTL_K
#define NU SOFTCTL_NU
#define NSOFT SOFTCTL_NSOFT
#define NS1 SOFTCTL_NSOFT_1
#define NSD SOFTCTL_NS
#define NSS SOFTCTL_NSS
#define NHIST SOFTCTL_NH
#define BIG ((softctl_real)1e30)
#define EPS_MACH (sizeof(softctl_real) == sizeof(float) ? (softctl_real)1.1920929e-07 : (softctl_real)2.220446049250313e-16)

static int finite_all(const softctl_real *v, int n) {
    int i;
    for (i = 0; i < n; i++)
        if (!isfinite(v[i])) return 0;
    return 1;
}

static softctl_real clipr(softctl_real v, softctl_real lo, softctl_real hi) {
    return v < lo ? lo : (v > hi ? hi : v);
}

/* every estimated pressure within its plausible range (MPCBase._check_estimate) */
static int plausible(const softctl_real *x0) {
    int c;
    for (c = 0; c < NX; c++)
        if (x0[c] < softctl_x0_lo[c] || x0[c] > softctl_x0_hi[c]) return 0;
    return 1;
}

/* a DAQP problem on the controller's arrays, and its workspace (DAQP allocates it here) */
static int daqp_problem(softctl_mpc *m, DAQPProblem *p, DAQPWorkspace *w, int n, int mm, int ms,
                        softctl_real *H, softctl_real *f, softctl_real *A, softctl_real *bu,
                        softctl_real *bl, int *sense) {
    p->n = n;
    p->m = mm;
    p->ms = ms;
    p->H = H;
    p->f = f;
    p->A = A;
    p->bupper = bu;
    p->blower = bl;
    p->sense = sense;
    p->break_points = NULL;
    p->nh = 0;
    p->problem_type = 0;
    memset(w, 0, sizeof(DAQPWorkspace));
    w->settings = &m->qsettings;
    return setup_daqp(p, w, NULL) < 0 ? SOFTCTL_E_SETUP : SOFTCTL_OK;
}

/* DAQP problem q: 0 = without soft limits (NU variables), 1 = with them (NU + NSD) */
static int qp_setup(softctl_mpc *m, int q) {
    int nz = q ? SOFTCTL_NZS : NU;
    int ns = q ? NSD : 0;
    int nsoft_rows = q ? NSS * NSD : 0;
    int m_rate = NU - NX;
    int mA = m_rate + nsoft_rows;
    int mm = nz + mA;
    int i, r;
    softctl_real *A = m->qA[q], *H = m->qH[q];
    memset(A, 0, sizeof(m->qA[q]));
    memset(H, 0, sizeof(m->qH[q]));
    for (r = 0; r < m_rate; r++) {          /* U_j - U_{j-1}, knot j >= 1 */
        A[r * nz + NX + r] = 1;
        A[r * nz + r] = -1;
    }
#if SOFTCTL_NS > 0   /* no soft rows without soft limits (and no r % 0 to compile) */
    for (r = 0; r < nsoft_rows; r++)
        A[(m_rate + r) * nz + NU + r % NSD] = -softctl_side_sign[r % NSD];
#endif
    for (i = 0; i < nz; i++) H[i * nz + i] = 1;
    for (i = 0; i < mm; i++) {
        m->qbu[q][i] = BIG;
        m->qbl[q][i] = -BIG;
        m->qsense[q][i] = 0;
    }
    for (i = 0; i < nz; i++) m->qf[q][i] = 0;
    for (i = NU; i < nz; i++) m->qbl[q][i] = 0;
    for (r = 0; r < m_rate; r++) {
        m->qbu[q][nz + r] = softctl_rate_bound[NX + r];
        m->qbl[q][nz + r] = -softctl_rate_bound[NX + r];
    }
    (void)ns;
    m->qwarm[q] = 0;
    return daqp_problem(m, &m->qp[q], &m->work[q], nz, mm, nz, H, m->qf[q], A, m->qbu[q], m->qbl[q],
                        m->qsense[q]);
}

/* QP q as DAQP's least-distance problem (no Hessian, no linear term): every row general,
   in the order of problem q (the bounds of the n variables, the rate rows, the soft rows),
   so the two share multipliers and warm starts. ldp_solve writes the rows each time. */
static int ldp_setup(softctl_mpc *m, int q) {
    const int n = q ? SOFTCTL_NZS : NU, mm = q ? SOFTCTL_M_SOFT : SOFTCTL_M_LDP;
    int i;
    memset(m->ldpA[q], 0, sizeof(m->ldpA[q]));
    for (i = 0; i < mm; i++) {
        m->ldpA[q][i * n + i % n] = 1;   /* until the first solve: nonzero rows */
        m->ldpbu[q][i] = BIG;
        m->ldpbl[q][i] = -BIG;
        m->ldpsense[q][i] = 0;
    }
    return daqp_problem(m, &m->ldp[q], &m->ldpwork[q], n, mm, 0, NULL, NULL, m->ldpA[q], m->ldpbu[q],
                        m->ldpbl[q], m->ldpsense[q]);
}

int softctl_mpc_init(softctl_mpc *m, const softctl_real *u_init) {
    int c, h, j;
    if (m == NULL) return SOFTCTL_E_INPUT;
    memset(m, 0, sizeof(*m));
    for (c = 0; c < NX; c++) {
        softctl_real u = u_init ? u_init[c] : 0;
        if (!isfinite(u)) return SOFTCTL_E_INPUT;
        m->u_last[c] = clipr(u, softctl_lo[c], softctl_hi[c]);
    }
    for (h = 0; h < NHIST; h++)
        for (c = 0; c < NX; c++) m->hist[h * NX + c] = m->u_last[c];
    for (j = 0; j < KK; j++)
        for (c = 0; c < NX; c++) m->Ubar[j * NX + c] = m->u_last[c] / softctl_pscale;
    m->mu = softctl_w_prox;
    daqp_default_settings(&m->qsettings);
    m->qsettings.primal_tol = softctl_qp_tol;
    m->qsettings.iter_limit = softctl_max_iter;
    m->qsettings.eq_reduction = DAQP_EQ_REDUCTION_OFF;
    m->n_qp = NSD > 0 ? 2 : 1;
    for (j = 0; j < 2 * m->n_qp; j++) {
        int e = j < m->n_qp ? qp_setup(m, j) : ldp_setup(m, j - m->n_qp);
        if (e != SOFTCTL_OK) {
            softctl_mpc_free(m);
            return e;
        }
    }
    m->ready = 1;
    return SOFTCTL_OK;
}

void softctl_mpc_free(softctl_mpc *m) {
    int q;
    for (q = 0; q < 2; q++) {
        if (m->work[q].settings != NULL) {
            m->work[q].settings = NULL; /* ours, not DAQP's */
            free_daqp_workspace(&m->work[q]);
            free_daqp_ldp(&m->work[q]);
        }
    }
    for (q = 0; q < 2; q++) {
        if (m->ldpwork[q].settings != NULL) {
            m->ldpwork[q].settings = NULL;
            free_daqp_workspace(&m->ldpwork[q]);
            free_daqp_ldp(&m->ldpwork[q]);
        }
    }
    m->ready = 0;
}

int softctl_mpc_pin(softctl_mpc *m, int c, softctl_real value) {
    if (m == NULL) return SOFTCTL_E_INPUT;
    if (c < 0 || c >= NX || !isfinite(value) || value < softctl_lo[c] || value > softctl_hi[c])
        return SOFTCTL_E_CHANNEL;
    m->pinned[c] = 1;
    m->pin_value[c] = value;
    return SOFTCTL_OK;
}

int softctl_mpc_unpin(softctl_mpc *m, int c) {
    if (m == NULL) return SOFTCTL_E_INPUT;
    if (c < 0 || c >= NX) return SOFTCTL_E_CHANNEL;
    m->pinned[c] = 0;
    return SOFTCTL_OK;
}

void softctl_mpc_routes(const softctl_mpc *m, long *counts) {
    int i;
    for (i = 0; i < 5; i++) counts[i] = m->route[i];
}

int softctl_mpc_sizeof(void) { return (int)sizeof(softctl_mpc); }
int softctl_real_size(void) { return (int)sizeof(softctl_real); }
void softctl_mpc_dims(int *nx, int *n, int *k) { *nx = NX; *n = NH; *k = KK; }
void softctl_mpc_bounds(softctl_real *lo, softctl_real *hi) {
    int c;
    for (c = 0; c < NX; c++) { lo[c] = softctl_lo[c]; hi[c] = softctl_hi[c]; }
}

/* one step of the disturbance filter with the measured tip meas and the model tip
   (MPCBase._filter_disturbance): an innovation beyond softctl_innovation_max is a glitch,
   rejected (d kept); else d += g (innovation - d), which keeps |d| within the bound too */
static void filter_disturbance(softctl_mpc *m, const softctl_real *meas, const softctl_real *tip,
                               int *rejected, softctl_real *innovation) {
    softctl_real inn[3], n2;
    int i;
    for (i = 0; i < 3; i++) inn[i] = meas[i] - tip[i];
    n2 = inn[0] * inn[0] + inn[1] * inn[1] + inn[2] * inn[2];
    *innovation = (softctl_real)sqrt(n2);
    if (!(n2 <= softctl_innovation_max * softctl_innovation_max)) {
        *rejected = 1;
        m->disturbance_rejects += 1;
        return;
    }
    for (i = 0; i < 3; i++) m->d[i] = m->d[i] + softctl_disturbance_gain * (inn[i] - m->d[i]);
}

/* |d| <= softctl_innovation_max (MPCBase._bound_disturbance): scaled back onto that sphere;
   a NaN/inf (only a caller writing m->d can make one) resets it to zero */
static void bound_disturbance(softctl_mpc *m) {
    softctl_real *d = m->d, big, r, s0, s1, s2;
    const softctl_real bmax = softctl_innovation_max;
    int i;
    if (d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= bmax * bmax) return;
    big = (softctl_real)fabs(d[0]);
    if ((softctl_real)fabs(d[1]) > big) big = (softctl_real)fabs(d[1]);
    if ((softctl_real)fabs(d[2]) > big) big = (softctl_real)fabs(d[2]);
    if (!isfinite(big)) {
        for (i = 0; i < 3; i++) d[i] = 0;
        return;
    }
    s0 = d[0] / big;
    s1 = d[1] / big;
    s2 = d[2] / big;
    r = big * (softctl_real)sqrt(s0 * s0 + s1 * s1 + s2 * s2);
    if (r > bmax)
        for (i = 0; i < 3; i++) d[i] = d[i] * (bmax / r);
}

/* offset-free correction from a tip tracker or the measured pose (MPCBase._update_disturbance);
   *rejected = 1 when the measurement was refused, *innovation its size (m; -1 without one) */
static void update_disturbance(softctl_mpc *m, const softctl_real *x0, softctl_real payload,
                               const softctl_sensors *s, int *rejected, softctl_real *innovation) {
    softctl_real tip[3], tm[3];
#if SOFTCTL_TIP_OK
    softctl_real bend[2], len, length, bx, by, th, a, b;
#endif
    *rejected = 0;
    *innovation = -1;
    if (s == NULL) return;
    if (s->has_tip && isfinite(s->tip[0] + s->tip[1] + s->tip[2])) {
        /* the tip tracker is the direct measurement: used first, for every model */
        m->c_arg[0] = x0;
        m->c_arg[1] = &payload;
        m->c_res[0] = tip;
#if SOFTCTL_HAS_PAYLOAD
        if (payload != 0) softctl_tip_p(m->c_arg, m->c_res, m->c_iw, m->c_w, 0);
        else
#endif
        softctl_tip_0(m->c_arg, m->c_res, m->c_iw, m->c_w, 0);
        filter_disturbance(m, s->tip, tip, rejected, innovation);
        return;
    }
#if SOFTCTL_TIP_OK
    if (!(s->has_length || s->has_alpha || s->has_beta)) return;
    m->c_arg[0] = x0;
    m->c_arg[1] = &payload;
    m->c_res[0] = tip;
    m->c_res[1] = bend;
    m->c_res[2] = &len;
#if SOFTCTL_HAS_PAYLOAD
    if (payload != 0) softctl_pose_p(m->c_arg, m->c_res, m->c_iw, m->c_w, 0);
    else
#endif
    softctl_pose_0(m->c_arg, m->c_res, m->c_iw, m->c_w, 0);
    length = s->has_length ? s->length : len;
    bx = bend[0];
    by = bend[1];
    th = (softctl_real)hypot(bx, by);
    if (s->has_alpha && s->has_beta) {
        a = s->alpha;
        b = s->beta;
        bx = a * (softctl_real)cos(b);
        by = a * (softctl_real)sin(b);
    } else if (s->has_alpha && th > 1e-9) {
        bx = bx * s->alpha / th;
        by = by * s->alpha / th;
    } else if (s->has_beta) {
        b = s->beta;
        bx = th * (softctl_real)cos(b);
        by = th * (softctl_real)sin(b);
    }
    if (!(isfinite(length) && isfinite(bx) && isfinite(by))) return;
    m->c_arg[0] = &length;
    m->c_arg[1] = &bx;
    m->c_arg[2] = &by;
    m->c_res[0] = tm;
    softctl_cc_tip(m->c_arg, m->c_res, m->c_iw, m->c_w, 0);
    filter_disturbance(m, tm, tip, rejected, innovation);
#else
    (void)tm;
#endif
}

/* The limit-free QP's unconstrained minimiser, z = -H^-1 f, and whether it keeps every
   bound and rate row: DAQP's own first test (daqp_check_unconstrained: the same rows,
   the same primal tolerance, the same pivot and condition limits under which DAQP takes
   that route), done here without the rest of DAQP's set-up. The usual step, far from
   every bound, then costs one Cholesky factorisation H = R'R (right-looking, rows of R
   contiguous so the updates vectorise) and two triangular solves. The factor is left in
   m->chol and z in m->zmin. Returns 1 when z keeps every row; 2 when a row would be
   violated or a pair of bounds is an equality (a pinned channel: DAQP holds it as one and
   skips the test), for ldp_solve; 0 when a pivot or the condition estimate is where DAQP
   regularises the Hessian (DAQP solves the QP itself). */
static int unconstrained_minimiser(softctl_mpc *m) {
    softctl_real *Rf = m->chol, *z = m->zmin, *y = m->zwork;
    const softctl_real *H = m->qH[0], *f = m->qf[0], *bu = m->qbu[0], *bl = m->qbl[0];
    const softctl_real tol = m->qsettings.primal_tol, zero_tol = m->qsettings.zero_tol;
    const softctl_real eps_mach = EPS_MACH;
    softctl_real pmin = BIG, pmax = 0;
    int i, j, k, equal = 0;
    for (i = 0; i < NU; i++)
        if (bu[i] - bl[i] < zero_tol) equal = 1;
    for (i = 0; i < NU - NX; i++)
        if (bu[NU + i] - bl[NU + i] < zero_tol) equal = 1;
    for (i = 0; i < NU; i++)   /* upper triangle (solve() writes H exactly symmetric) */
        for (j = i; j < NU; j++) Rf[i * NU + j] = H[i * NU + j];
    /* two pivots per sweep: the trailing rows are read and written once per pair */
    for (j = 0; j < NU; j += 2) {
        softctl_real *restrict r0 = &Rf[j * NU];
        softctl_real *restrict r1 = &Rf[(j + 1 < NU ? j + 1 : j) * NU];
        const int two = j + 1 < NU;
        softctl_real p = r0[j], d;
        if (!(p > zero_tol)) return 0;
        if (p < pmin) pmin = p;
        if (p > pmax) pmax = p;
        d = (softctl_real)sqrt(p);
        r0[j] = d;
        for (k = j + 1; k < NU; k++) r0[k] /= d;
        if (two) {
            const softctl_real c = r0[j + 1];
            for (k = j + 1; k < NU; k++) r1[k] -= c * r0[k];
            p = r1[j + 1];
            if (!(p > zero_tol)) return 0;
            if (p < pmin) pmin = p;
            if (p > pmax) pmax = p;
            d = (softctl_real)sqrt(p);
            r1[j + 1] = d;
            for (k = j + 2; k < NU; k++) r1[k] /= d;
        }
        for (i = j + 1 + two; i < NU; i++) {   /* trailing rows: A_i -= R_ji R_j (+ R_j+1,i R_j+1) */
            softctl_real *restrict ri = &Rf[i * NU];
            const softctl_real c0 = r0[i], c1 = two ? r1[i] : 0;
            for (k = i; k < NU; k++) ri[k] -= c0 * r0[k] + c1 * r1[k];
        }
    }
    if (!(pmin > zero_tol * pmax) ||
        !(NU * eps_mach * DAQP_COND_DEFER_MARGIN * pmax / pmin <= DAQP_HESSIAN_COND_EPS)) return 0;
    for (i = 0; i < NU; i++) y[i] = f[i];
    for (i = 0; i < NU; i++) {   /* R' y = f, by columns of R' (rows of R) */
        const softctl_real *ri = &Rf[i * NU];
        const softctl_real yi = (y[i] /= ri[i]);
        for (k = i + 1; k < NU; k++) y[k] -= ri[k] * yi;
    }
    for (i = NU - 1; i >= 0; i--) {   /* R z = -y */
        const softctl_real *ri = &Rf[i * NU];
        softctl_real s = -y[i];
        for (k = i + 1; k < NU; k++) s -= ri[k] * z[k];
        z[i] = s / ri[i];
    }
    for (i = 0; i < NU; i++)
        if (!isfinite(z[i])) return 0;
    if (equal) return 2;
    for (i = 0; i < NU; i++)
        if (bu[i] - z[i] < -tol || bl[i] - z[i] > tol) return 2;
    for (i = 0; i < NU - NX; i++) {   /* rate rows: U_{j} - U_{j-1} */
        softctl_real s = z[NX + i] - z[i];
        if (bu[NU + i] - s < -tol || bl[NU + i] - s > tol) return 2;
    }
    return 1;
}

/* R^-1 by rows, from R X = I, upwards (X is upper triangular); and the two terms of
   DAQP's condition estimate cond(H) >= max (H^-1)_ii max H_ii (H^-1 = X X': a row's
   squared norm is (H^-1)_ii) */
static void inverse_factor(softctl_mpc *m) {
    const softctl_real *Rf = m->chol;
    softctl_real *X = m->rinv;
    int i, j, k;
    m->hinv_max = m->hmax = 0;
    for (i = NU - 1; i >= 0; i--) {
        softctl_real *restrict xi = &X[i * NU];
        const softctl_real *ri = &Rf[i * NU];
        const softctl_real di = 1 / ri[i];
        for (k = 0; k < NU; k++) xi[k] = 0;
        xi[i] = 1;
        for (j = i + 1; j < NU; j++) {
            const softctl_real c = ri[j];
            const softctl_real *restrict xj = &X[j * NU];
            for (k = j; k < NU; k++) xi[k] -= c * xj[k];
        }
        for (k = i; k < NU; k++) xi[k] *= di;
    }
    for (i = 0; i < NU; i++) {
        softctl_real s2 = 0;
        for (k = i; k < NU; k++) s2 += X[i * NU + k] * X[i * NU + k];
        if (s2 > m->hinv_max) m->hinv_max = s2;
        if (m->qH[0][i * NU + i] > m->hmax) m->hmax = m->qH[0][i * NU + i];
    }
}

/* QP q (0: limit-free, 1: with the soft limits) with active rows, from the factor
   H = R'R of the knot block and the unconstrained minimiser z_min that
   unconstrained_minimiser left. With z = z_min + R1^-1 u (R1 = R, and for q = 1 the
   slacks' sqrt(h_s) beside it) the cost is |u|^2/2 plus a constant, and a row
   bl <= a'z <= bu becomes bl - a'z_min <= a'R1^-1 u <= bu - a'z_min: DAQP solves this
   least-distance problem (the form it reduces every QP to) on rows that cost little to
   form: a knot bound's row is a row of R^-1, a rate row the difference of two, a soft row
   its U-part times R^-1. DAQP's own set-up would factorise H again, invert the factor
   and multiply every general row by the inverse (update_R, finish_Rinv, update_M). The
   same rows, primal tolerance and warm start (the multipliers of problem q, whose rows
   are these in the same order), and the condition test DAQP's set-up applies once it has
   inverted the factor (daqp_finish_Rinv: where it would regularise the Hessian or refine
   the solution, DAQP's own set-up solves). Returns 1 with the solution in m->qx[q], 0 if
   the test fails or DAQP did not solve it (the caller then lets DAQP solve problem q). */
static int ldp_solve(softctl_mpc *m, int q, int *exitflag, int *iters) {
    const int n = q ? SOFTCTL_NZS : NU, ns = n - NU, mm = m->ldp[q].m;
    const softctl_real *bu = m->qbu[q], *bl = m->qbl[q], *z = m->zmin, *X = m->rinv;
    softctl_real *A = m->ldpA[q], *u = m->ldpu[q], *x = m->qx[q];
    softctl_real *lbu = m->ldpbu[q], *lbl = m->ldpbl[q];
    softctl_real zs[NSD + 1] = {0}, is[NSD + 1] = {0};   /* the slacks' minimiser and 1/sqrt(h_s) */
    DAQPResult res;
    int i, k, r, s;
    softctl_real hinv = 0, hm = 0;
    if (!m->rinv_done) {
        inverse_factor(m);
        m->rinv_done = 1;
    }
    hinv = m->hinv_max;
    hm = m->hmax;
    for (s = 0; s < ns; s++) {   /* the slacks' diagonal block: (H^-1)_ss = 1 / h_s */
        const softctl_real h = m->qH[1][(NU + s) * n + NU + s];
        if (1 / h > hinv) hinv = 1 / h;
        if (h > hm) hm = h;
    }
    if (!(n * EPS_MACH * hinv * hm <= DAQP_HESSIAN_COND_EPS) || !(hinv * hm <= DAQP_REFINE_COND)) return 0;
    for (i = 0; i < NU; i++) {   /* knot bounds: rows of R^-1 */
        softctl_real *restrict ai = &A[i * n];
        const softctl_real *restrict xi = &X[i * NU];
        for (k = 0; k < NU; k++) ai[k] = xi[k];
        for (; k < n; k++) ai[k] = 0;
        lbu[i] = bu[i] - z[i];
        lbl[i] = bl[i] - z[i];
    }
    for (s = 0; s < ns; s++) {   /* slacks: s >= 0, a row e_s / sqrt(h_s) */
        const softctl_real h = m->qH[1][(NU + s) * n + NU + s];
        softctl_real *ai = &A[(NU + s) * n];
        is[s] = 1 / (softctl_real)sqrt(h);
        zs[s] = -m->qf[1][NU + s] / h;
        for (k = 0; k < n; k++) ai[k] = 0;
        ai[NU + s] = is[s];
        lbu[NU + s] = bu[NU + s] - zs[s];
        lbl[NU + s] = bl[NU + s] - zs[s];
    }
    for (r = 0; r < NU - NX; r++) {   /* rate rows: U_{j} - U_{j-1} */
        softctl_real *restrict ar = &A[(n + r) * n];
        const softctl_real *restrict a1 = &X[(NX + r) * NU], *restrict a0 = &X[r * NU];
        const softctl_real shift = z[NX + r] - z[r];
        for (k = 0; k < NU; k++) ar[k] = a1[k] - a0[k];
        for (; k < n; k++) ar[k] = 0;
        lbu[n + r] = bu[n + r] - shift;
        lbl[n + r] = bl[n + r] - shift;
    }
    for (r = NU - NX; r < mm - n; r++) {   /* soft rows (q = 1): [Ac R^-1, -sign / sqrt(h_s)] */
        const softctl_real *ac = &m->qA[1][r * n];
        softctl_real *restrict ar = &A[(n + r) * n];
        softctl_real shift = 0;
        for (k = 0; k < n; k++) ar[k] = 0;
        for (i = 0; i < NU; i++) {
            const softctl_real c = ac[i];
            const softctl_real *restrict xi = &X[i * NU];
            if (c == 0) continue;
            for (k = i; k < NU; k++) ar[k] += c * xi[k];
            shift += c * z[i];
        }
        for (s = 0; s < ns; s++) {
            ar[NU + s] = ac[NU + s] * is[s];
            shift += ac[NU + s] * zs[s];
        }
        lbu[n + r] = bu[n + r] - shift;
        lbl[n + r] = bl[n + r] - shift;
    }
    for (i = 0; i < mm; i++) m->ldpsense[q][i] = 0;
    if (m->qwarm[q]) daqp_dual_init_active(&m->ldp[q], m->qlam_warm[q]);
    res.x = u;
    res.lam = m->qlam[q];
    if (daqp_update_ldp(DAQP_UPDATE_M | DAQP_UPDATE_d | DAQP_UPDATE_sense, &m->ldpwork[q], &m->ldp[q]) < 0)
        return 0;
    daqp_solve(&res, &m->ldpwork[q]);
    *exitflag = res.exitflag;
    *iters = res.iter;
    if (!(res.exitflag == DAQP_EXIT_OPTIMAL || res.exitflag == DAQP_EXIT_OPTIMAL_INEXACT) ||
        !finite_all(u, n)) return 0;
    for (i = 0; i < NU; i++) {   /* z = z_min + R1^-1 u */
        const softctl_real *xi = &X[i * NU];
        softctl_real t = z[i];
        for (k = i; k < NU; k++) t += xi[k] * u[k];
        x[i] = t;
    }
    for (s = 0; s < ns; s++) x[NU + s] = zs[s] + is[s] * u[NU + s];
    return 1;
}

/* one DAQP solve of problem q with the data in m->qH/qf/qbu/qbl (and qA for q = 1) */
static int qp_solve(softctl_mpc *m, int q, int *exitflag, int *iters) {
    DAQPResult res;
    int i, mm = m->qp[q].m, mask;
    for (i = 0; i < mm; i++) m->qsense[q][i] = 0;
    if (m->qwarm[q]) daqp_dual_init_active(&m->qp[q], m->qlam_warm[q]);
    mask = DAQP_UPDATE_Rinv | DAQP_UPDATE_v | DAQP_UPDATE_d | DAQP_UPDATE_sense |
           DAQP_UPDATE_unconstrained | (q ? DAQP_UPDATE_M : 0);
    res.x = m->qx[q];
    res.lam = m->qlam[q];
    if (daqp_update_ldp(mask, &m->work[q], &m->qp[q]) < 0) {
        *exitflag = -100;
        *iters = 0;
        return 0;
    }
    daqp_solve(&res, &m->work[q]);
    *exitflag = res.exitflag;
    *iters = res.iter;
    return (res.exitflag == DAQP_EXIT_OPTIMAL || res.exitflag == DAQP_EXIT_OPTIMAL_INEXACT) &&
           finite_all(m->qx[q], m->qp[q].n);
}

/* RTIController.condense + _solve; returns 1 with the knot values (Pa) in U */
static int solve(softctl_mpc *m, softctl_real payload, const softctl_real *ref,
                 softctl_real *U, int *exitflag, int *iters, int *soft_used) {
    int k, j, c, i, v, w;
    softctl_real cs, f, up[NX], ok = 0;
    softctl_real *H = m->Hk, *g = m->g;
    const softctl_real *ub = m->Ubar;
    softctl_real mu_used = m->mu;
    int q;
    /* linearisation point: the shifted plan's pressures */
    for (k = 0; k < NH; k++)
        for (c = 0; c < NX; c++) {
            softctl_real x = m->F[k * NX + c];
            for (j = 0; j < KK; j++) x += softctl_Ts[(k * KK + j) * NX + c] * ub[j * NX + c];
            m->X[k * NX + c] = x;
        }
    for (k = 0; k < NH; k++) {
        m->c_arg[0] = &m->X[k * NX];
        m->c_arg[1] = &payload;
        m->c_res[0] = &m->tip[k * 3];
        m->c_res[1] = &m->jt[k * NX * 3];
        m->c_res[2] = &m->cons[k * NS1];
        m->c_res[3] = &m->jct[k * NX * NS1];
#if SOFTCTL_HAS_PAYLOAD
        if (payload != 0) softctl_stage_p(m->c_arg, m->c_res, m->c_iw, m->c_w, 0);
        else
#endif
        softctl_stage_0(m->c_arg, m->c_res, m->c_iw, m->c_w, 0);
    }
    /* The Gauss-Newton tip rows are L = [J_k diag(Tsw[k, j, :])] (stage k, knot j), never
       formed: H = L'L = sum_k D_k' (J_k' J_k) D_k is accumulated stage by stage from the
       n x n block M_k = J_k' J_k over the knots the stage reaches (nreach), and g = L' r from
       q_k = J_k' r_k. Row v of stage k's term is Tsw[k, v] P[cv, w] with
       P[c, w] = Tsw[k, w] M_k[c, w mod n], added to the upper triangle of H as one axpy per
       row (contiguous, so it vectorises, where a sum over stages per entry does not). */
    for (v = 0; v < NU; v++) {
        for (w = v; w < NU; w++) H[v * NU + w] = softctl_R[v * NU + w];
        g[v] = 0;
    }
    for (k = 0; k < NH; k++) {
        const softctl_real *J = &m->jt[k * NX * 3];
        const softctl_real *restrict tk = &softctl_Tsw[k * NU];
        const int kr = softctl_nreach[k], nr = kr * NX;
        softctl_real dxw[NX], rk[3], Mk[NX * NX], qk[NX];
        int jv, cv, cw;
        for (c = 0; c < NX; c++) {
            softctl_real t = 0;
            for (j = 0; j < kr; j++) t += tk[j * NX + c] * ub[j * NX + c];
            dxw[c] = t;
        }
        for (i = 0; i < 3; i++) {   /* residual r = c0 - L Ubar */
            softctl_real t = (m->tip[k * 3 + i] + m->d[i] - ref[k * 3 + i]) * softctl_wsq;
            for (c = 0; c < NX; c++) t -= J[c * 3 + i] * dxw[c];
            rk[i] = t;
        }
        for (c = 0; c < NX; c++) {
            for (w = c; w < NX; w++)
                Mk[c * NX + w] = Mk[w * NX + c] =
                    J[c * 3] * J[w * 3] + J[c * 3 + 1] * J[w * 3 + 1] + J[c * 3 + 2] * J[w * 3 + 2];
            qk[c] = J[c * 3] * rk[0] + J[c * 3 + 1] * rk[1] + J[c * 3 + 2] * rk[2];
        }
        for (c = 0; c < NX; c++) {
            softctl_real *restrict pc = &m->P[c * NU];
            for (j = 0; j < kr; j++)
                for (cw = 0; cw < NX; cw++) pc[j * NX + cw] = tk[j * NX + cw] * Mk[c * NX + cw];
        }
        for (jv = 0, v = 0; jv < kr; jv++)
            for (cv = 0; cv < NX; cv++, v++) {
                const softctl_real a = tk[v];
                const softctl_real *restrict p = &m->P[cv * NU];
                softctl_real *restrict h = &H[v * NU];
                for (w = v; w < nr; w++) h[w] += a * p[w];
                g[v] += a * qk[cv];
            }
    }
    cs = 0;
    for (v = 0; v < NU; v++) {
        for (w = v + 1; w < NU; w++) H[w * NU + v] = H[v * NU + w];
        cs += H[v * NU + v];
    }
    cs /= NU;
    if (cs == 0) cs = 1;
    for (v = 0; v < NU; v++) H[v * NU + v] += m->mu * cs;
    for (c = 0; c < NX; c++) up[c] = m->u_last[c] / softctl_pscale;
    for (v = 0; v < NU; v++) g[v] -= m->mu * cs * ub[v];
    for (c = 0; c < NX; c++) g[c] -= softctl_r_rate * up[c];
    f = 2 / cs;
    for (v = 0; v < NU * NU; v++) H[v] *= f;
    for (v = 0; v < NU; v++) g[v] *= f;
    /* knot bounds: pressure bounds, pinned channels reachable at the rate bound */
    for (j = 0; j < KK; j++)
        for (c = 0; c < NX; c++) {
            v = j * NX + c;
            if (m->pinned[c]) {
                softctl_real rr = softctl_rate_max * (softctl_real)(softctl_knots[j] + 1);
                softctl_real p = clipr(m->pin_value[c], m->u_last[c] - rr, m->u_last[c] + rr);
                m->klo[v] = m->khi[v] = p / softctl_pscale;
            } else {
                m->klo[v] = softctl_lo[c] / softctl_pscale;
                m->khi[v] = softctl_hi[c] / softctl_pscale;
            }
        }
    *soft_used = 0;
    *iters = 0;
    for (q = 0; q < m->n_qp; q++) {
        int nz = q ? SOFTCTL_NZS : NU, it = 0;   /* = m->qp[q].n, known to the compiler */
        softctl_real *qH = m->qH[q];
        if (q == 1) {
            /* linearised soft outputs at the limit-free solution, soft stages */
            int viol = 0, s, sd;
            const softctl_real *z = m->qx[0];
            for (s = 0; s < NSS && !viol; s++) {
                int ks = softctl_soft_stages[s];
                softctl_real dX[NX];
                for (c = 0; c < NX; c++) {
                    softctl_real t = 0;
                    for (j = 0; j < KK; j++)
                        t += softctl_Ts[(ks * KK + j) * NX + c] * (z[j * NX + c] - ub[j * NX + c]);
                    dX[c] = t;
                }
                for (sd = 0; sd < NSD; sd++) {
                    int lim = softctl_side_lim[sd];
                    softctl_real gl = m->cons[ks * NS1 + lim];
                    for (c = 0; c < NX; c++) gl += m->jct[(ks * NX + c) * NS1 + lim] * dX[c];
                    if (softctl_side_lo[sd] - gl > 1e-12 || gl - softctl_side_hi[sd] > 1e-12) viol = 1;
                }
            }
            if (!viol) break;
            /* soft rows: lo <= Ac U - sign s <= hi */
            for (s = 0; s < NSS; s++) {
                int ks = softctl_soft_stages[s];
                for (sd = 0; sd < NSD; sd++) {
                    int lim = softctl_side_lim[sd], row = (NU - NX) + s * NSD + sd;
                    softctl_real *Ar = &m->qA[1][row * nz];
                    softctl_real gb = m->cons[ks * NS1 + lim] / softctl_side_scale[sd];
                    softctl_real sl = softctl_side_lo[sd] / softctl_side_scale[sd];
                    softctl_real sh = softctl_side_hi[sd] / softctl_side_scale[sd];
                    for (j = 0; j < KK; j++)
                        for (c = 0; c < NX; c++) {
                            v = j * NX + c;
                            Ar[v] = m->jct[(ks * NX + c) * NS1 + lim] * softctl_Ts[(ks * KK + j) * NX + c] /
                                    softctl_side_scale[sd];
                            gb -= Ar[v] * ub[v];
                        }
                    m->qbl[1][nz + row] = softctl_side_sign[sd] < 0 ? sl - gb : -BIG;
                    m->qbu[1][nz + row] = softctl_side_sign[sd] > 0 ? sh - gb : BIG;
                }
            }
            *soft_used = 1;
        }
        for (v = 0; v < NU; v++) {
            for (w = 0; w < NU; w++) qH[v * nz + w] = H[v * NU + w];
            m->qf[q][v] = g[v];
        }
        for (v = NU; v < nz; v++) {
            qH[v * nz + v] = softctl_P_slack / cs > softctl_slack_floor ? softctl_P_slack / cs
                                                                         : softctl_slack_floor;
            m->qf[q][v] = softctl_q_slack / cs;
        }
        for (v = 0; v < NU; v++) {
            m->qbu[q][v] = m->khi[v];
            m->qbl[q][v] = m->klo[v];
        }
        for (c = 0; c < NX; c++) {
            softctl_real hi = up[c] + softctl_rate_bound[c], lo = up[c] - softctl_rate_bound[c];
            if (hi < m->qbu[q][c]) m->qbu[q][c] = hi;
            if (lo > m->qbl[q][c]) m->qbl[q][c] = lo;
        }
        ok = 0;
        if (q == 0) {
            int um = unconstrained_minimiser(m);
            m->factored = um != 0;
            m->rinv_done = 0;
            if (um == 1) {
                /* DAQP's result for this case: optimal, one iteration, no active constraint */
                for (v = 0; v < m->qp[0].m; v++) m->qlam[0][v] = 0;
                for (v = 0; v < NU; v++) m->qx[0][v] = m->zmin[v];
                *exitflag = DAQP_EXIT_OPTIMAL;
                it = 1;
                ok = 1;
                m->route[0]++;
            }
        }
        if (!ok && m->factored && ldp_solve(m, q, exitflag, &it)) {
            ok = 1;
            m->route[q ? 3 : 1]++;
        }
        if (!ok) {
            ok = qp_solve(m, q, exitflag, &it);
            m->route[q ? 4 : 2]++;
        }
        *iters += it;
        m->used_qp = q;
        if (!ok) break;
    }
    ok = ok && 1;
    m->mu = ok ? softctl_w_prox : (mu_used * 10 < softctl_mu_max ? mu_used * 10 : softctl_mu_max);
    if (ok)
        for (v = 0; v < NU; v++) U[v] = m->qx[m->used_qp][v];
    return ok != 0;
}

int softctl_mpc_step(softctl_mpc *m, const softctl_real *x0, softctl_real payload,
                     const softctl_real *ref, const softctl_sensors *sensors,
                     softctl_real *u_out, softctl_mpc_info *info) {
    int k, c, h, j, ok, exitflag = 0, iters = 0, soft_used = 0, fallback, rejected;
    softctl_real U[NU], u[NX], innovation;
    if (m == NULL) return SOFTCTL_E_INPUT;
    if (!m->ready || x0 == NULL || ref == NULL || u_out == NULL || !finite_all(x0, NX) ||
        !plausible(x0) || !finite_all(ref, 3 * NH) || !isfinite(payload) || payload < 0) {
        if (u_out != NULL)
            for (c = 0; c < NX; c++) u_out[c] = m->u_last[c];
        return m->ready ? SOFTCTL_E_INPUT : SOFTCTL_E_SETUP;
    }
#if !SOFTCTL_HAS_PAYLOAD
    payload = 0;
#endif
    update_disturbance(m, x0, payload, sensors, &rejected, &innovation);
    bound_disturbance(m);
    for (k = 0; k < NH; k++)
        for (c = 0; c < NX; c++) {
            softctl_real x = softctl_apow[k * NX + c] * x0[c];
            for (h = 0; h < NHIST; h++) x += softctl_Gh[(k * NHIST + h) * NX + c] * m->hist[h * NX + c];
            m->F[k * NX + c] = x;
        }
    ok = solve(m, payload, ref, U, &exitflag, &iters, &soft_used);
    if (ok) {
        /* plan = B U (Pa); next linearisation point: the plan shifted by one step */
        for (k = 0; k < NH; k++)
            for (c = 0; c < NX; c++) {
                softctl_real s = 0;
                for (j = 0; j < KK; j++) s += softctl_B[k * KK + j] * U[j * NX + c];
                m->plan[k * NX + c] = s * softctl_pscale;
            }
        m->has_plan = 1;
        m->plan_index = 0;
        for (j = 0; j < KK; j++)
            for (c = 0; c < NX; c++) {
                softctl_real s = 0;
                int i2;
                for (i2 = 0; i2 < KK; i2++) s += softctl_B_shift[j * KK + i2] * U[i2 * NX + c];
                m->Ubar[j * NX + c] = s;
            }
        {   /* the used QP's active set starts its next solve */
            int q = m->used_qp, i, mm = m->qp[q].m, any = 0;
            for (i = 0; i < mm; i++) {
                m->qlam_warm[q][i] = m->qlam[q][i];
                if (m->qlam[q][i] != 0) any = 1;
            }
            m->qwarm[q] = any;
        }
        for (c = 0; c < NX; c++) u[c] = m->plan[c];
        fallback = 0;
    } else {
        fallback = 1;
        if (m->has_plan && m->plan_index + 1 < NH) {
            m->plan_index += 1;
            for (c = 0; c < NX; c++) u[c] = m->plan[m->plan_index * NX + c];
        } else {
            for (c = 0; c < NX; c++) u[c] = m->u_last[c];
        }
        if (m->has_plan) {   /* linearise around the rest of the plan, held at its end */
            int p0 = m->plan_index < NH - 1 ? m->plan_index : NH - 1;
            for (j = 0; j < KK; j++) {
                int st = p0 + softctl_knots[j];
                if (st > NH - 1) st = NH - 1;
                for (c = 0; c < NX; c++) m->Ubar[j * NX + c] = m->plan[st * NX + c] / softctl_pscale;
            }
        }
        m->qwarm[0] = m->qwarm[1] = 0;
    }
    for (c = 0; c < NX; c++) {
        softctl_real v = clipr(u[c], m->u_last[c] - softctl_rate_max, m->u_last[c] + softctl_rate_max);
        u[c] = clipr(v, softctl_lo[c], softctl_hi[c]);
    }
    for (h = 0; h + 1 < NHIST; h++)
        for (c = 0; c < NX; c++) m->hist[h * NX + c] = m->hist[(h + 1) * NX + c];
    for (c = 0; c < NX; c++) {
        m->hist[(NHIST - 1) * NX + c] = u[c];
        m->u_last[c] = u[c];
        u_out[c] = u[c];
    }
    m->steps += 1;
    if (info) {
        info->fallback = fallback;
        info->soft_qp = soft_used;
        info->qp_exitflag = exitflag;
        info->qp_iterations = iters;
        info->mu = m->mu;
        for (c = 0; c < 3; c++) info->disturbance[c] = m->d[c];
        info->disturbance_rejected = rejected;
        info->disturbance_rejects = m->disturbance_rejects;
        info->innovation = innovation;
    }
    return SOFTCTL_OK;
}
