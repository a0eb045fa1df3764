/* The hard-bounded SQP step with the QP condensed to the N inputs and solved by DAQP.
 *
 * Glue around two casadi-generated functions of the same file (kneeaan.mpc.condensed):
 *   KN_LIN(w, p) -> (H nonzeros, ∇f, [A_k B_k] per interval, c_k, step lower/upper bounds)
 *     the QP of one Gauss–Newton iteration in the reduced (hard) layout
 *     [θ_0, θ̇_0, u_0, θ_1, θ̇_1, u_1, ..., θ_N, θ̇_N], continuity rows
 *     A_k Δx_k + B_k Δu_k − Δx_{k+1} = −c_k (checked when the code is generated);
 *   KN_FIN(w, p, Δw, λ bounds, λ continuity, QP residual) -> the step's outputs
 *     (kneeaan.mpc.sqp).
 * Between them: the numerical condensing Δw = M z + m (a forward recursion over the
 * intervals), the condensed Hessian Mᵀ H M and gradient Mᵀ (H m + ∇f) with H sparse,
 * DAQP (its C API, a workspace allocated once per memory slot, the working set started
 * from the multipliers given as input, i.e. from the previous solution's active set) on
 * the input bounds and the state rows active in that warm start, again with the rows its
 * solution violates added until none is; then the step by the forward recursion and the
 * multipliers of the continuity rows by the backward recursion of the stationarity in
 * the states. The prelude written by kneeaan.mpc.condensed defines the KN_* sizes, names
 * and index tables.
 */
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include <daqp/api.h>
#include <daqp/daqp.h>
#include <daqp/utils.h>

#define KN_CAT2(a, b) a##b
#define KN_CAT(a, b) KN_CAT2(a, b)
#define KN_NG (2 * KN_N)       /* continuity rows */
#define KN_NC (3 * KN_N)       /* DAQP constraints of the full QP: N bounds, 2N rows */
#define KN_MAX_MEM 256

/* index of θ_k (and θ̇_k = +1) and of u_k in the reduced layout */
#define KN_X(k) (3 * (k))
#define KN_U(k) (3 * (k) + 2)

int KN_LIN(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int KN_FIN(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);

typedef struct {
    /* linearisation */
    casadi_real hnz[KN_NNZ_H], grad[KN_NR], ab[6 * KN_N], c[KN_NG], lb[KN_NR], ub[KN_NR];
    /* condensing */
    casadi_real M[KN_NR * KN_N], m[KN_NR], T[KN_NR * KN_N], y[KN_NR];
    /* the QP for DAQP: the input bounds, then the state rows in `rows` (in that order) */
    c_float H[KN_N * KN_N], f[KN_N], A[KN_NG * KN_N], blower[KN_NC], bupper[KN_NC];
    c_float row_lower[KN_NG], row_upper[KN_NG];
    int sense[KN_NC], rows[KN_NG], n_rows, in_qp[KN_NG];
    c_float x[KN_N], lam[KN_NC];
    DAQPProblem qp;
    DAQPWorkspace work;
    DAQPSettings settings;
    int ready;
    /* expansion */
    casadi_real step[KN_NR], lam_x[KN_NR], lam_a[KN_NG], r[KN_NR], violation;
    /* work of the generated functions */
    const casadi_real* arg[KN_SZ_ARG];
    casadi_real* res[KN_SZ_RES];
    casadi_int iw[KN_SZ_IW + 1];
    casadi_real w[KN_SZ_W + 1];
} kn_slot;

/* memory slots: allocated by _checkout, marked free by _release and then reused */
static kn_slot* kn_slots[KN_MAX_MEM];
static int kn_used[KN_MAX_MEM];

static void kn_setup(kn_slot* s) {
    DAQPProblem* qp = &s->qp;
    int i;
    daqp_default_settings(&s->settings);
    s->settings.primal_tol = KN_PRIMAL_TOL;
    s->settings.iter_limit = KN_ITER_LIMIT;
    /* a positive definite placeholder with every row: setup_daqp allocates for the
     * largest QP (3N constraints) and forms its LDP once */
    /* not diagonal: see kn_daqp */
    for (i = 0; i < KN_N; ++i) s->H[i * KN_N + i] = 2.0;
    for (i = 0; i + 1 < KN_N; ++i) s->H[i * KN_N + i + 1] = 0.5;
    for (i = 0; i < KN_NG; ++i) s->A[i * KN_N + i / 2] = 1.0;
    for (i = 0; i < KN_NC; ++i) {
        s->blower[i] = -DAQP_INF;
        s->bupper[i] = DAQP_INF;
    }
    qp->n = KN_N; qp->m = KN_NC; qp->ms = KN_N;
    qp->H = s->H; qp->f = s->f; qp->A = s->A;
    qp->blower = s->blower; qp->bupper = s->bupper; qp->sense = s->sense;
    s->work.settings = &s->settings;
    s->work.bnb = NULL;
    s->ready = setup_daqp(qp, &s->work, NULL) >= 0;
}

/* DAQP's working set from the signs of multipliers (casadi's convention: λ < 0 at a
 * lower bound, λ > 0 at an upper bound). */
static int kn_sense(casadi_real lam) {
    return lam < 0 ? (ACTIVE | LOWER) : (lam > 0 ? ACTIVE : 0);
}

/* Put state row q (x_{q/2+1}, component q%2) into the QP as its last row. */
static void kn_add_row(kn_slot* s, int q, int sense) {
    const int n = KN_N, i = s->n_rows++;
    memcpy(s->A + i * n, s->M + (KN_X(q / 2 + 1) + q % 2) * n, n * sizeof(c_float));
    s->blower[n + i] = s->row_lower[q];
    s->bupper[n + i] = s->row_upper[q];
    s->sense[n + i] = sense;
    s->rows[i] = q;
    s->in_qp[q] = 1;
}

/* Solve the QP of slot s with the rows added so far, from the working set in s->sense;
 * `factor`: the Hessian changed (else only rows were added). 0 on success. */
static int kn_daqp(kn_slot* s, int factor) {
    DAQPResult result;
    int i, mask = UPDATE_M | UPDATE_d | UPDATE_sense;
    if (factor) mask |= UPDATE_Rinv | UPDATE_v;
    /* DAQP 0.5 keeps a diagonal Hessian's factor in RinvD and sets Rinv to NULL; a second
     * diagonal Hessian in a row (m = 0 over the horizon: no tracking term) then writes
     * through the NULL: give it its buffer back first */
    if (factor && s->work.Rinv == NULL && s->work.RinvD != NULL) {
        s->work.Rinv = s->work.RinvD;
        s->work.RinvD = NULL;
    }
    s->qp.m = s->work.m = KN_N + s->n_rows;
    if (update_ldp(mask, &s->work) < 0) return 1;
    reset_daqp_workspace(&s->work);
    if (activate_constraints(&s->work) < 0) {  /* an over-determined warm start: start cold */
        for (i = 0; i < s->qp.m; ++i) s->sense[i] = 0;
        update_ldp(UPDATE_sense, &s->work);
        reset_daqp_workspace(&s->work);
    }
    result.x = s->x;
    result.lam = s->lam;
    daqp_solve(&result, &s->work);
    /* the iteration limit is the tick's, over all runs: what is left for the next one */
    s->settings.iter_limit -= s->work.iterations - 1;
    return result.exitflag == EXIT_OPTIMAL ? 0 : 1;
}

/* The state rows violated by the QP's solution go into the QP (0: none, it is solved). */
static int kn_add_violated(kn_slot* s) {
    const int n = KN_N;
    int q, j, added = 0;
    c_float v;
    for (q = 0; q < KN_NG; ++q) {
        const c_float* mq = s->M + (KN_X(q / 2 + 1) + q % 2) * n;
        if (s->in_qp[q]) continue;
        for (j = 0, v = 0.0; j < n; ++j) v += mq[j] * s->x[j];
        if (v > s->row_upper[q] + KN_PRIMAL_TOL || v < s->row_lower[q] - KN_PRIMAL_TOL) {
            kn_add_row(s, q, 0);
            added = 1;
        }
    }
    return added;
}

static int kn_evaluate(kn_slot* s, const casadi_real** arg, casadi_real** res) {
    const int n = KN_N, nr = KN_NR;
    const casadi_real *w_in = arg[0], *lam_w_in = arg[1], *lam_g_in = arg[2], *p_in = arg[3];
    casadi_real *M = s->M, *T = s->T, *m = s->m;
    int i, j, k, q, r, col, hi;
    casadi_real v, a0, a1;

    /* the linearisation */
    s->arg[0] = w_in; s->arg[1] = p_in;
    s->res[0] = s->hnz; s->res[1] = s->grad; s->res[2] = s->ab; s->res[3] = s->c;
    s->res[4] = s->lb; s->res[5] = s->ub;
    if (KN_LIN(s->arg, s->res, s->iw, s->w, 0)) return 1;

    /* condensing: the rows of M and m, stage by stage */
    memset(M, 0, sizeof(s->M));
    m[KN_X(0)] = s->lb[KN_X(0)];          /* the measured state: fixed step */
    m[KN_X(0) + 1] = s->lb[KN_X(0) + 1];
    for (k = 0; k < n; ++k) {
        const casadi_real* ab = s->ab + 6 * k;  /* A_k column-major, then B_k */
        casadi_real *x0 = M + KN_X(k) * n, *x1 = x0 + n;
        casadi_real *y0 = M + KN_X(k + 1) * n, *y1 = y0 + n;
        M[KN_U(k) * n + k] = 1.0;
        m[KN_U(k)] = 0.0;
        for (j = 0; j < k; ++j) {
            y0[j] = ab[0] * x0[j] + ab[2] * x1[j];
            y1[j] = ab[1] * x0[j] + ab[3] * x1[j];
        }
        y0[k] = ab[4];
        y1[k] = ab[5];
        a0 = m[KN_X(k)]; a1 = m[KN_X(k) + 1];
        m[KN_X(k + 1)] = ab[0] * a0 + ab[2] * a1 + s->c[2 * k];
        m[KN_X(k + 1) + 1] = ab[1] * a0 + ab[3] * a1 + s->c[2 * k + 1];
    }
/* leading columns of row r of M that may be non-zero */
#define KN_HI(r) ((r) % 3 == 2 ? (r) / 3 + 1 : (r) / 3)
    /* T = H M and y = H m + ∇f, H sparse (compressed columns) */
    memset(T, 0, sizeof(s->T));
    memcpy(s->y, s->grad, sizeof(s->y));
    for (col = 0; col < nr; ++col) {
        const casadi_real* mc = M + col * n;
        hi = KN_HI(col);
        for (q = KN_H_COLIND[col]; q < KN_H_COLIND[col + 1]; ++q) {
            casadi_real h = s->hnz[q];
            casadi_real* tr = T + KN_H_ROW[q] * n;
            for (j = 0; j < hi; ++j) tr[j] += h * mc[j];
            s->y[KN_H_ROW[q]] += h * m[col];
        }
    }
    /* upper triangle of Mᵀ T (DAQP reads the upper triangle) and Mᵀ y */
    memset(s->H, 0, sizeof(s->H));
    memset(s->f, 0, sizeof(s->f));
    for (r = 0; r < nr; ++r) {
        const casadi_real *mr = M + r * n, *tr = T + r * n;
        const int t_hi = KN_T_HI[r];  /* T's row r is zero from column t_hi on */
        hi = KN_HI(r);
        for (i = 0; i < hi; ++i) {
            casadi_real mi = mr[i];
            c_float* hrow = s->H + i * n;
            for (j = i; j < t_hi; ++j) hrow[j] += mi * tr[j];
            s->f[i] += mi * s->y[r];
        }
    }
    /* the input bounds, and the state rows the warm start has active */
    for (k = 0; k < n; ++k) {
        s->blower[k] = s->lb[KN_U(k)];
        s->bupper[k] = s->ub[KN_U(k)];
        s->sense[k] = kn_sense(lam_w_in[KN_WS_U[k]]);
    }
    s->n_rows = 0;
    for (q = 0; q < KN_NG; ++q) {
        r = KN_X(q / 2 + 1) + q % 2;
        v = s->lb[r] - m[r];
        s->row_lower[q] = v < -DAQP_INF ? -DAQP_INF : v;
        v = s->ub[r] - m[r];
        s->row_upper[q] = v > DAQP_INF ? DAQP_INF : v;
        s->in_qp[q] = 0;
        i = kn_sense(lam_g_in[KN_WS_XLO[q]] + lam_g_in[KN_WS_XUP[q]]);
        if (i) kn_add_row(s, q, i);
    }
    /* DAQP on these; while its solution violates a state row, again with those rows
     * added (from the solution's working set). A relaxation's solution that satisfies
     * every row is the QP's solution. Rows only come in: at most 2N + 1 solves, and
     * KN_ITER_LIMIT DAQP iterations in all. */
    s->settings.iter_limit = KN_ITER_LIMIT;
    if (kn_daqp(s, 1)) return 1;
    while (kn_add_violated(s)) {
        if (s->settings.iter_limit <= 1) return 1;  /* no iteration left */
        for (i = 0; i < s->work.m; ++i) s->sense[i] = kn_sense(s->lam[i]);
        if (kn_daqp(s, 0)) return 1;
    }

    /* the step, by the forward recursion of the continuity rows */
    s->step[KN_X(0)] = m[KN_X(0)];
    s->step[KN_X(0) + 1] = m[KN_X(0) + 1];
    for (k = 0; k < n; ++k) {
        const casadi_real* ab = s->ab + 6 * k;
        a0 = s->step[KN_X(k)]; a1 = s->step[KN_X(k) + 1];
        s->step[KN_U(k)] = s->x[k];
        s->step[KN_X(k + 1)] = ab[0] * a0 + ab[2] * a1 + ab[4] * s->x[k] + s->c[2 * k];
        s->step[KN_X(k + 1) + 1] = ab[1] * a0 + ab[3] * a1 + ab[5] * s->x[k]
                                   + s->c[2 * k + 1];
    }
    /* the QP's largest residual: bounds of the step (the continuity rows hold by
     * construction, up to rounding) */
    s->violation = 0.0;
    for (r = 0; r < nr; ++r) {
        v = s->lb[r] - s->step[r];
        if (v > s->violation) s->violation = v;
        v = s->step[r] - s->ub[r];
        if (v > s->violation) s->violation = v;
    }
    if (s->violation != s->violation) s->violation = INFINITY;  /* NaN */

    /* bound multipliers; the stationarity residual H Δw + ∇f + λ without the rows */
    memset(s->lam_x, 0, sizeof(s->lam_x));
    for (k = 0; k < n; ++k) s->lam_x[KN_U(k)] = s->lam[k];
    for (i = 0; i < s->n_rows; ++i) {
        q = s->rows[i];
        s->lam_x[KN_X(q / 2 + 1) + q % 2] = s->lam[n + i];
    }
    memcpy(s->r, s->grad, sizeof(s->r));
    for (col = 0; col < nr; ++col)
        for (q = KN_H_COLIND[col]; q < KN_H_COLIND[col + 1]; ++q)
            s->r[KN_H_ROW[q]] += s->hnz[q] * s->step[col];
    for (r = 0; r < nr; ++r) s->r[r] += s->lam_x[r];
    /* continuity multipliers: λ_{N-1} = r(x_N), λ_k = r(x_{k+1}) + A_{k+1}ᵀ λ_{k+1} */
    s->lam_a[2 * n - 2] = s->r[KN_X(n)];
    s->lam_a[2 * n - 1] = s->r[KN_X(n) + 1];
    for (k = n - 2; k >= 0; --k) {
        const casadi_real* ab = s->ab + 6 * (k + 1);
        a0 = s->lam_a[2 * k + 2]; a1 = s->lam_a[2 * k + 3];
        s->lam_a[2 * k] = s->r[KN_X(k + 1)] + ab[0] * a0 + ab[1] * a1;
        s->lam_a[2 * k + 1] = s->r[KN_X(k + 1) + 1] + ab[2] * a0 + ab[3] * a1;
    }
    /* the measured state's bound multiplier closes the stationarity in x_0 */
    a0 = s->lam_a[0]; a1 = s->lam_a[1];
    s->lam_x[KN_X(0)] = -(s->r[KN_X(0)] + s->ab[0] * a0 + s->ab[1] * a1);
    s->lam_x[KN_X(0) + 1] = -(s->r[KN_X(0) + 1] + s->ab[2] * a0 + s->ab[3] * a1);

    s->arg[0] = w_in; s->arg[1] = p_in; s->arg[2] = s->step; s->arg[3] = s->lam_x;
    s->arg[4] = s->lam_a; s->arg[5] = &s->violation;
    for (i = 0; i < 5; ++i) s->res[i] = res[i];
    return KN_FIN(s->arg, s->res, s->iw, s->w, 0) ? 1 : 0;
}

CASADI_SYMBOL_EXPORT int KN_FN(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                               casadi_real* w, int mem) {
    (void)iw; (void)w;
    if (mem < 0 || mem >= KN_MAX_MEM || !kn_used[mem] || !kn_slots[mem]->ready) return 1;
    return kn_evaluate(kn_slots[mem], arg, res);
}

CASADI_SYMBOL_EXPORT int KN_CAT(KN_FN, _checkout)(void) {
    int mem;
    for (mem = 0; mem < KN_MAX_MEM && kn_used[mem]; ++mem) {}
    if (mem == KN_MAX_MEM) return -1;
    if (!kn_slots[mem]) {
        kn_slots[mem] = (kn_slot*) calloc(1, sizeof(kn_slot));
        if (!kn_slots[mem]) return -1;
        kn_setup(kn_slots[mem]);
    }
    kn_used[mem] = 1;
    return mem;
}

CASADI_SYMBOL_EXPORT void KN_CAT(KN_FN, _release)(int mem) {
    if (mem >= 0 && mem < KN_MAX_MEM) kn_used[mem] = 0;
}
CASADI_SYMBOL_EXPORT void KN_CAT(KN_FN, _incref)(void) {}
CASADI_SYMBOL_EXPORT void KN_CAT(KN_FN, _decref)(void) {}
CASADI_SYMBOL_EXPORT casadi_int KN_CAT(KN_FN, _n_in)(void) { return 4; }
CASADI_SYMBOL_EXPORT casadi_int KN_CAT(KN_FN, _n_out)(void) { return 5; }

CASADI_SYMBOL_EXPORT int KN_CAT(KN_FN, _work)(casadi_int* sz_arg, casadi_int* sz_res,
                                             casadi_int* sz_iw, casadi_int* sz_w) {
    if (sz_arg) *sz_arg = 4;
    if (sz_res) *sz_res = 5;
    if (sz_iw) *sz_iw = 0;
    if (sz_w) *sz_w = 0;
    return 0;
}
