/* The learned ICBF filter's closed-form step in one C call (learning.fused_filter).
 *
 * Mirrors safefilter.filter.ICBFFilter.step for mode="closed_form" on the numpy
 * adapters of learning.fast_inference (one-row barrier h_θ, dynamics F_θ, policy
 * π_θ with its saturation) and the TrackingLaw / SimpleTrackingLaw:
 *
 *   p = (∂h/∂u)ᵀ,  q = −(∂h/∂x·F + ∂h/∂u·φ + γ(h)),  v = max(q,0)/‖p‖² · p
 *   u⁺ = u + Δt(φ + v)   (integral)      u⁺ = π(x) + Δt v   (paper)
 *
 * then the input-set guard, the barrier guard (bisection) and the look-ahead guard
 * (bisection toward the backup input), with the same tests in the same order as the
 * Python filter. Each network is an MLP y = W_L σ(… σ(W_1 r + b_1) …) + b_L on the raw
 * features r (plain coordinates, cos/sin of angles, then u), the input normalization
 * and output scaling already folded into W_1 and W_L by the Python side.
 *
 * Weights are packed once per layer in panels of outputs (pack_panels), so the forward
 * pass streams them in order with its accumulators in registers; the networks that need a
 * gradient (h_θ, π_θ) keep W_lᵀ packed the same way for the backward pass. In float64
 * (the default) every number is the numpy adapters' own; with float32=True every layer's
 * weights, activations and sums are float32 (the first and last layers, which carry the
 * folded normalization, are rounded too), the inputs and outputs stay float64.
 *
 * No numpy C API: arrays come in through the buffer protocol.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>

#define MAX_LAYERS 10
#define MAX_WIDTH 512
#define MAX_DIM 32

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && defined(__linux__)
#define KERNEL __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define KERNEL
#endif

enum { ACT_TANH = 0, ACT_RELU = 1, ACT_SOFTPLUS = 2 };
enum { SAT_NONE = 0, SAT_BALL = 1, SAT_PRIORITY = 2 };
enum { STATUS_SOLVED = 0, STATUS_INFEASIBLE = 1, STATUS_NONFINITE = 2 };

/* ------------------------------------------------------------------ kernels */

/* exp(y) for y in [−41, 0]: y = n ln 2 + r, |r| ≤ ln2/2, e^r by its Taylor series to r¹²
   (truncation < 2e-16), times 2ⁿ built from its exponent bits. Plain arithmetic, so
   the loop around it vectorizes (libm's exp does not). */
static inline double exp_nonpositive(double y) {
    const double log2e = 1.4426950408889634, ln2_hi = 6.93147180369123816490e-01,
                 ln2_lo = 1.90821492927058770002e-10, shifter = 6755399441055744.0;
    const double n = (y * log2e + shifter) - shifter; /* round to nearest */
    const double r = (y - n * ln2_hi) - n * ln2_lo;
    double p = 1.0 / 479001600.0;
    p = p * r + 1.0 / 39916800.0; p = p * r + 1.0 / 3628800.0; p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0; p = p * r + 1.0 / 5040.0; p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0; p = p * r + 1.0 / 24.0; p = p * r + 1.0 / 6.0;
    p = p * r + 0.5; p = p * r + 1.0; p = p * r + 1.0;
    const uint64_t bits = (uint64_t)((int64_t)n + 1023) << 52;
    double scale;
    memcpy(&scale, &bits, 8);
    return p * scale;
}

/* -------------------------------------------------------------------- MLPs */

/* One precision's weights: W_l packed for the forward pass (pack_panels), W_lᵀ packed
   for the backward pass (NULL where no gradient is taken), the biases, and W_L
   row-major (the backward pass's first rows). */
#define WEIGHTS_STRUCT(SFX, T)                                                          \
    typedef struct {                                                                    \
        T *wt[MAX_LAYERS], *w[MAX_LAYERS], *b[MAX_LAYERS], *row_last;                   \
    } weights##SFX##_t;
WEIGHTS_STRUCT(64, double)
WEIGHTS_STRUCT(32, float)

typedef struct {
    int layers;                 /* Linear layers L */
    int dims[MAX_LAYERS + 1];   /* dims[0] = features, dims[L] = outputs */
    int act;
    int f32;                    /* float32 storage and arithmetic: p32, else p64 */
    weights64_t p64;
    weights32_t p32;
} mlp_t;

typedef struct {
    int n, m, use_u, nplain, nang, dim;
    int plain[MAX_DIM], ang[MAX_DIM];
} feat_t;

/* hidden-layer derivatives σ′ of the last forward pass that asked for them */
typedef struct {
    double d[MAX_LAYERS][MAX_WIDTH];
} derivs_t;

static void mlp_free(mlp_t *net) {
    for (int l = 0; l < net->layers; l++) {
        free(net->p64.wt[l]); free(net->p64.w[l]); free(net->p64.b[l]);
        free(net->p32.wt[l]); free(net->p32.w[l]); free(net->p32.b[l]);
    }
    free(net->p64.row_last);
    free(net->p32.row_last);
    memset(net, 0, sizeof(*net));
}

/* Everything that depends on the arithmetic type T, written once (the packed kernel,
   tanh, the forward and backward passes, loading a layer) and instantiated for float64
   (SFX 64: 8 lanes, panels of 32/8/1 outputs) and float32 (SFX 32: 16 lanes, panels of
   64/16/1; half the bytes per weight). In float64 every operation is the one numpy's
   adapters do, up to the order of sums.

   Panels: a panel of width P starting at output i0 holds its in × P weights contiguously
   at offset i0·in, column j's P values together; the kernel keeps four LANES-wide
   accumulators in registers over a 4·LANES panel and streams its weights in order (the
   whole step's time: bench/fused_precision.py). */
#define DEFINE_PRECISION(SFX, T, LANES)                                                 \
    typedef T vec##SFX __attribute__((vector_size(LANES * sizeof(T))));                  \
                                                                                         \
    static int panel_width##SFX(int i0, int out) {                                       \
        const int big = out / (4 * LANES) * (4 * LANES);                                 \
        const int small = big + (out - big) / LANES * LANES;                             \
        return i0 < big ? 4 * LANES : (i0 < small ? LANES : 1);                          \
    }                                                                                    \
                                                                                         \
    /* packed[i0·in + j·P + k] = W[i0 + k, j] for W (out × in) row-major */              \
    static void pack_panels##SFX(const double *W, int out, int in, T *packed) {          \
        for (int i0 = 0; i0 < out;) {                                                    \
            const int P = panel_width##SFX(i0, out);                                     \
            for (int j = 0; j < in; j++)                                                 \
                for (int k = 0; k < P; k++)                                              \
                    packed[(size_t)i0 * in + (size_t)j * P + k] =                        \
                        (T)W[(size_t)(i0 + k) * in + j];                                 \
            i0 += P;                                                                     \
        }                                                                                \
    }                                                                                    \
                                                                                         \
    /* y (out) = b + W x, W packed by pack_panels; b may be NULL (zero) */               \
    KERNEL static void matvec##SFX(const T *restrict wp, const T *restrict b,            \
                                   const T *restrict x, T *restrict y, int in, int out) {\
        const size_t V = sizeof(vec##SFX);                                               \
        int i0 = 0;                                                                      \
        for (; i0 + 4 * LANES <= out; i0 += 4 * LANES) {                                 \
            const T *c = wp + (size_t)i0 * in;                                           \
            vec##SFX a0 = {0}, a1 = {0}, a2 = {0}, a3 = {0};                             \
            if (b) {                                                                     \
                memcpy(&a0, b + i0, V); memcpy(&a1, b + i0 + LANES, V);                  \
                memcpy(&a2, b + i0 + 2 * LANES, V); memcpy(&a3, b + i0 + 3 * LANES, V);  \
            }                                                                            \
            for (int j = 0; j < in; j++, c += 4 * LANES) {                               \
                vec##SFX w0, w1, w2, w3;                                                 \
                memcpy(&w0, c, V); memcpy(&w1, c + LANES, V);                            \
                memcpy(&w2, c + 2 * LANES, V); memcpy(&w3, c + 3 * LANES, V);            \
                const vec##SFX xv = x[j] - (vec##SFX){0}; /* broadcast */                \
                a0 += w0 * xv; a1 += w1 * xv; a2 += w2 * xv; a3 += w3 * xv;              \
            }                                                                            \
            memcpy(y + i0, &a0, V); memcpy(y + i0 + LANES, &a1, V);                      \
            memcpy(y + i0 + 2 * LANES, &a2, V); memcpy(y + i0 + 3 * LANES, &a3, V);      \
        }                                                                                \
        for (; i0 + LANES <= out; i0 += LANES) {                                         \
            const T *c = wp + (size_t)i0 * in;                                           \
            vec##SFX a0 = {0};                                                           \
            if (b) memcpy(&a0, b + i0, V);                                               \
            for (int j = 0; j < in; j++, c += LANES) {                                   \
                vec##SFX w0;                                                             \
                memcpy(&w0, c, V);                                                       \
                a0 += w0 * (x[j] - (vec##SFX){0});                                       \
            }                                                                            \
            memcpy(y + i0, &a0, V);                                                      \
        }                                                                                \
        for (; i0 < out; i0++) {                                                         \
            const T *c = wp + (size_t)i0 * in;                                           \
            T s = b ? b[i0] : (T)0;                                                      \
            for (int j = 0; j < in; j++) s += c[j] * x[j];                               \
            y[i0] = s;                                                                   \
        }                                                                                \
    }                                                                                    \
                                                                                         \
    /* a = tanh(z) = sign(z)(1 − e)/(1 + e), e = exp(−2|z|), in float64 (|z| capped at   \
       20, where tanh is 1 in float64); absolute error ≤ ~3e-16 against libm; NaN stays  \
       NaN */                                                                            \
    KERNEL static void tanh_array##SFX(const T *restrict z, T *restrict a, int k) {     \
        for (int i = 0; i < k; i++) {                                                    \
            double t = fabs((double)z[i]);                                               \
            t = t < 20.0 ? t : 20.0;                                                     \
            const double e = exp_nonpositive(-2.0 * t);                                  \
            a[i] = (T)copysign((1.0 - e) / (1.0 + e), (double)z[i]);                     \
        }                                                                                \
        for (int i = 0; i < k; i++)                                                      \
            if (z[i] != z[i]) a[i] = z[i];                                               \
    }                                                                                    \
                                                                                         \
    /* y (dims[L]) at raw features r; σ′ per hidden layer into D when D != NULL. ReLU    \
       keeps NaN as np.maximum does (the filter's non-finite fallback); Softplus follows  \
       torch's threshold: linear above 20. */                                            \
    static void mlp_forward##SFX(const mlp_t *net, const double *r, double *y,           \
                                 derivs_t *D) {                                          \
        const weights##SFX##_t *p = &net->p##SFX;                                        \
        T a[MAX_WIDTH], pre[MAX_WIDTH];                                                  \
        for (int i = 0; i < net->dims[0]; i++) a[i] = (T)r[i];                           \
        for (int l = 0; l < net->layers - 1; l++) {                                      \
            const int w = net->dims[l + 1];                                              \
            matvec##SFX(p->wt[l], p->b[l], a, pre, net->dims[l], w);                     \
            if (net->act == ACT_RELU) {                                                  \
                for (int i = 0; i < w; i++)                                              \
                    a[i] = pre[i] > 0 || pre[i] != pre[i] ? pre[i] : (T)0;               \
                if (D) for (int i = 0; i < w; i++) D->d[l][i] = pre[i] > 0 ? 1.0 : 0.0;  \
            } else if (net->act == ACT_TANH) {                                           \
                tanh_array##SFX(pre, a, w);                                              \
                if (D)                                                                   \
                    for (int i = 0; i < w; i++)                                          \
                        D->d[l][i] = 1.0 - (double)a[i] * (double)a[i];                  \
            } else {                                                                     \
                for (int i = 0; i < w; i++) {                                            \
                    const double z = pre[i];                                             \
                    a[i] = z > 20.0 ? (T)z : (T)log1p(exp(z));                           \
                    if (D) D->d[l][i] = z > 20.0 ? 1.0 : 1.0 / (1.0 + exp(-z));          \
                }                                                                        \
            }                                                                            \
        }                                                                                \
        const int L = net->layers;                                                       \
        matvec##SFX(p->wt[L - 1], p->b[L - 1], a, pre, net->dims[L - 1], net->dims[L]);  \
        for (int i = 0; i < net->dims[L]; i++) y[i] = (double)pre[i];                    \
    }                                                                                    \
                                                                                         \
    /* ∂y_o/∂r (dims[0]) after a forward pass that filled D: g_in = W_lᵀ (σ′ ⊙ g) */     \
    static void mlp_row_gradient##SFX(const mlp_t *net, const derivs_t *D, int o,        \
                                      double *g_r) {                                     \
        const weights##SFX##_t *p = &net->p##SFX;                                        \
        const int L = net->layers, wl = net->dims[L - 1];                                \
        T g[MAX_WIDTH], gin[MAX_WIDTH];                                                  \
        memcpy(g, p->row_last + (size_t)o * wl, sizeof(T) * (size_t)wl);                 \
        for (int l = L - 2; l >= 0; l--) {                                               \
            const int w = net->dims[l + 1];                                              \
            for (int i = 0; i < w; i++) g[i] *= (T)D->d[l][i];                           \
            matvec##SFX(p->w[l], NULL, g, gin, w, net->dims[l]);                         \
            memcpy(g, gin, sizeof(T) * (size_t)net->dims[l]);                            \
        }                                                                                \
        for (int j = 0; j < net->dims[0]; j++) g_r[j] = (double)g[j];                    \
    }                                                                                    \
                                                                                         \
    /* layer l from W (out × in, row-major), its transpose Wt (or NULL) and bias b;       \
       -1 when out of memory */                                                          \
    static int load_layer##SFX(weights##SFX##_t *p, int l, int last, const double *W,    \
                               const double *Wt, const double *b, int out, int in) {     \
        const size_t count = (size_t)out * (size_t)in;                                   \
        p->wt[l] = malloc(sizeof(T) * count);                                            \
        p->b[l] = malloc(sizeof(T) * (size_t)out);                                       \
        if (Wt) p->w[l] = malloc(sizeof(T) * count);                                     \
        if (last) p->row_last = malloc(sizeof(T) * count);                               \
        if (!p->wt[l] || !p->b[l] || (Wt && !p->w[l]) || (last && !p->row_last))         \
            return -1;                                                                   \
        pack_panels##SFX(W, out, in, p->wt[l]);                                          \
        if (Wt) pack_panels##SFX(Wt, in, out, p->w[l]);                                  \
        for (int i = 0; i < out; i++) p->b[l][i] = (T)b[i];                              \
        if (last)                                                                        \
            for (size_t i = 0; i < count; i++) p->row_last[i] = (T)W[i];                 \
        return 0;                                                                        \
    }

DEFINE_PRECISION(64, double, 8)
DEFINE_PRECISION(32, float, 16)

static void mlp_forward(const mlp_t *net, const double *r, double *y, derivs_t *D) {
    if (net->f32)
        mlp_forward32(net, r, y, D);
    else
        mlp_forward64(net, r, y, D);
}

static void mlp_row_gradient(const mlp_t *net, const derivs_t *D, int o, double *g_r) {
    if (net->f32)
        mlp_row_gradient32(net, D, o, g_r);
    else
        mlp_row_gradient64(net, D, o, g_r);
}

/* raw features: x[plain], cos x[ang], sin x[ang], then u */
static void feat_raw(const feat_t *f, const double *x, const double *u, double *r) {
    const int p = f->nplain, k = f->nang;
    for (int i = 0; i < p; i++) r[i] = x[f->plain[i]];
    for (int i = 0; i < k; i++) {
        r[p + i] = cos(x[f->ang[i]]);
        r[p + k + i] = sin(x[f->ang[i]]);
    }
    if (f->use_u)
        for (int j = 0; j < f->m; j++) r[p + 2 * k + j] = u[j];
}

/* g (n [+ m]) = g_r · ∂r/∂(x, u) */
static void feat_pullback(const feat_t *f, const double *r, const double *g_r, double *g) {
    const int p = f->nplain, k = f->nang;
    const int total = f->n + (f->use_u ? f->m : 0);
    for (int i = 0; i < total; i++) g[i] = 0.0;
    for (int i = 0; i < p; i++) g[f->plain[i]] += g_r[i];
    for (int i = 0; i < k; i++)
        g[f->ang[i]] += -r[p + k + i] * g_r[p + i] + r[p + i] * g_r[p + k + i];
    if (f->use_u)
        for (int j = 0; j < f->m; j++) g[f->n + j] += g_r[p + 2 * k + j];
}

/* ---------------------------------------------------------- the saturation */

/* y = ψ(s)·z/s, S = ∂y/∂z (d × d, row-major), dc = ∂y/∂c (learning.fast_inference._soft_ball) */
static void soft_ball(const double *z, int d, double c, double knee, double *y, double *S,
                      double *dc) {
    double ss = 0.0;
    for (int i = 0; i < d; i++) ss += z[i] * z[i];
    const double s = sqrt(ss + 1e-12);
    const double a = knee * c;
    if (s <= a) {
        for (int i = 0; i < d; i++) {
            y[i] = z[i];
            if (dc) dc[i] = 0.0;
            for (int j = 0; j < d; j++) S[i * d + j] = i == j ? 1.0 : 0.0;
        }
        return;
    }
    const double w = c - a, tau = (s - a) / w, t = tanh(tau);
    const double psi = a + w * t, dpsi = 1.0 - t * t;
    const double g = psi / s, dg = (dpsi * s - psi) / (s * s);
    const double dpsi_dc = knee + (1.0 - knee) * t - dpsi * (knee + (1.0 - knee) * tau);
    for (int i = 0; i < d; i++) {
        y[i] = g * z[i];
        if (dc) dc[i] = dpsi_dc * z[i] / s;
        for (int j = 0; j < d; j++) S[i * d + j] = (i == j ? g : 0.0) + (dg / s) * z[i] * z[j];
    }
}

typedef struct {
    mlp_t net;
    feat_t feat;
    int sat;            /* SAT_* */
    double radius, knee, fraction;
    int nkeep, nrest, keep[MAX_DIM], rest[MAX_DIM];
} policy_t;

/* π (m) and, when J != NULL, ∂π/∂x (m × n, row-major) at x; D is scratch for σ′ */
static void policy_eval(const policy_t *P, const double *x, double *pi, double *J,
                        derivs_t *D) {
    const int m = P->net.dims[P->net.layers], n = P->feat.n, dim = P->feat.dim;
    double r[MAX_DIM], raw[MAX_DIM], Jr[MAX_DIM * MAX_DIM], gr[MAX_DIM], gx[MAX_DIM];
    feat_raw(&P->feat, x, NULL, r);
    mlp_forward(&P->net, r, raw, J ? D : NULL);
    if (J) {
        for (int o = 0; o < m; o++) {
            mlp_row_gradient(&P->net, D, o, gr);
            feat_pullback(&P->feat, r, gr, gx);
            memcpy(Jr + o * n, gx, sizeof(double) * (size_t)n);
        }
    }
    (void)dim;
    if (P->sat == SAT_NONE) {
        memcpy(pi, raw, sizeof(double) * (size_t)m);
        if (J) memcpy(J, Jr, sizeof(double) * (size_t)(m * n));
        return;
    }
    double S[MAX_DIM * MAX_DIM];
    if (P->sat == SAT_BALL) {
        soft_ball(raw, m, P->radius, P->knee, pi, S, NULL);
    } else { /* learning.networks.priority_saturation */
        const int kk = P->nkeep, kr = P->nrest;
        double zk[MAX_DIM] = {0}, zr[MAX_DIM] = {0}, pk[MAX_DIM], o[MAX_DIM], dodb[MAX_DIM];
        double Sp[MAX_DIM * MAX_DIM], So[MAX_DIM * MAX_DIM];
        for (int i = 0; i < kk; i++) zk[i] = raw[P->keep[i]];
        for (int i = 0; i < kr; i++) zr[i] = raw[P->rest[i]];
        soft_ball(zk, kk, P->fraction * P->radius, 0.0, pk, Sp, NULL);
        double pp = 0.0;
        for (int i = 0; i < kk; i++) pp += pk[i] * pk[i];
        const double b = sqrt(P->radius * P->radius - pp);
        soft_ball(zr, kr, b, 0.0, o, So, dodb);
        double db[MAX_DIM]; /* ∂b/∂z_keep = −(p · Sp)/b */
        for (int j = 0; j < kk; j++) {
            double s = 0.0;
            for (int i = 0; i < kk; i++) s += pk[i] * Sp[i * kk + j];
            db[j] = -s / b;
        }
        for (int i = 0; i < m * m; i++) S[i] = 0.0;
        for (int i = 0; i < kk; i++) {
            pi[P->keep[i]] = pk[i];
            for (int j = 0; j < kk; j++) S[P->keep[i] * m + P->keep[j]] = Sp[i * kk + j];
        }
        for (int i = 0; i < kr; i++) {
            pi[P->rest[i]] = o[i];
            for (int j = 0; j < kr; j++) S[P->rest[i] * m + P->rest[j]] = So[i * kr + j];
            for (int j = 0; j < kk; j++) S[P->rest[i] * m + P->keep[j]] = dodb[i] * db[j];
        }
    }
    if (J) {
        for (int i = 0; i < m; i++)
            for (int j = 0; j < n; j++) {
                double s = 0.0;
                for (int k = 0; k < m; k++) s += S[i * m + k] * Jr[k * n + j];
                J[i * n + j] = s;
            }
    }
}

/* ------------------------------------------------------------------ model */

typedef struct {
    PyObject_HEAD
    mlp_t dyn, bar;
    feat_t dyn_feat, bar_feat;
    policy_t pol;
    int n, m;
    double dt, gamma0, gain;
    int gamma_kind;     /* 0 linear γ₀h, 1 cubic γ₀(h + h³) */
    int law_kind;       /* 0 tracking (∂π/∂x·F − K(u − π)), 1 simple (−K(u − π)) */
    int paper;          /* input_update == "paper" */
    int has_set;
    double u_center[MAX_DIM], u_radius;
    int barrier_guard, lookahead_guard;
    double backup[MAX_DIM], margin;
    int guard_bisections, lookahead_bisections;
    int shift_dim, shift_index[MAX_DIM];
    int warm_start;                 /* the guards' warm-started bisection (ICBFFilter) */
    int has_hint[2];                /* [barrier guard, look-ahead guard] */
    double hint[2];
    long long passes[4]; /* F values, h values, h gradients, π Jacobians */
    int ready;           /* __init__ succeeded (it runs once) */
    derivs_t scratch;    /* σ′ of the passes that need a gradient (kept off the C stack) */
} ModelObject;

static double bar_value(ModelObject *M, const double *x, const double *u) {
    double r[MAX_DIM], y[1];
    feat_raw(&M->bar_feat, x, u, r);
    mlp_forward(&M->bar, r, y, NULL);
    M->passes[1]++;
    return y[0];
}

static void dyn_value(ModelObject *M, const double *x, const double *u, double *f) {
    double r[MAX_DIM];
    feat_raw(&M->dyn_feat, x, u, r);
    mlp_forward(&M->dyn, r, f, NULL);
    M->passes[0]++;
}

/* the look-ahead guard's state within one step */
typedef struct {
    ModelObject *M;
    const double *x;
    int have_tau;
    double tau, now;
    int use_now;
    int have_hb;  /* h(x, u_b), which τ and the backup's barrier-guard test both read */
    double hb;
} look_t;

static double look_h_backup(look_t *L) {
    if (!L->have_hb) {
        L->hb = bar_value(L->M, L->x, L->M->backup);
        L->have_hb = 1;
    }
    return L->hb;
}

static int look_above(look_t *L, double h) {
    if (!isfinite(h)) return 0;
    if (h >= L->M->margin) return 1;
    if (!L->have_tau) {
        const double hb = look_h_backup(L);
        const double floor0 = hb > 0.0 ? hb : 0.0;      /* Python max(0.0, hb) */
        L->tau = floor0 < L->M->margin ? floor0 : L->M->margin; /* min(μ, ·) */
        L->have_tau = 1;
    }
    return h >= L->tau;
}

static int look_predicted_safe(look_t *L, const double *c, int is_backup) {
    ModelObject *M = L->M;
    double f[MAX_DIM], xn[MAX_DIM];
    dyn_value(M, L->x, c, f);
    for (int i = 0; i < M->n; i++) xn[i] = L->x[i] + M->dt * f[i];
    if (!look_above(L, bar_value(M, xn, c))) return 0;
    return is_backup || look_above(L, bar_value(M, xn, M->backup));
}

static int look_ok(look_t *L, const double *c, int is_backup) {
    if (!look_predicted_safe(L, c, is_backup)) return 0;
    if (!L->use_now) return 1;
    const double h = is_backup ? look_h_backup(L) : bar_value(L->M, L->x, c);
    return isfinite(h) && h >= L->now;
}

/* safefilter.filter._last_passing: the fraction s of good → bad with ok(s) (or s = 0) and
   not ok(s + 2⁻ᵇ) (or s + 2⁻ᵇ = 1); the guard's hint from the last step first, kept when
   it is such a boundary, else bisection. */
typedef int (*passes_fn)(void *ctx, const double *candidate);

static double last_passing(ModelObject *M, int guard, passes_fn ok, void *ctx,
                           const double *good, const double *bad, int bisections) {
    const int m = M->m;
    double st[MAX_DIM], cand[MAX_DIM];
    for (int i = 0; i < m; i++) st[i] = bad[i] - good[i];
    if (M->warm_start && M->has_hint[guard] && M->hint[guard] >= 0.0 && M->hint[guard] < 1.0) {
        const double hint = M->hint[guard], up = hint + ldexp(1.0, -bisections);
        int keep = 1;
        if (hint != 0.0) {
            for (int i = 0; i < m; i++) cand[i] = good[i] + hint * st[i];
            keep = ok(ctx, cand);
        }
        if (keep && up < 1.0) {
            for (int i = 0; i < m; i++) cand[i] = good[i] + up * st[i];
            keep = !ok(ctx, cand);
        }
        if (keep) return hint;
    }
    double lo = 0.0, hi = 1.0;
    for (int it = 0; it < bisections; it++) {
        const double mid = 0.5 * (lo + hi);
        for (int i = 0; i < m; i++) cand[i] = good[i] + mid * st[i];
        if (ok(ctx, cand)) lo = mid;
        else hi = mid;
    }
    return lo;
}

static void remember(ModelObject *M, int guard, double fraction) {
    M->hint[guard] = fraction;
    M->has_hint[guard] = 1;
}

typedef struct {
    ModelObject *M;
    const double *x;
    double threshold;
} barrier_ctx_t;

static int barrier_ok(void *ctx, const double *c) {
    barrier_ctx_t *B = (barrier_ctx_t *)ctx;
    const double hc = bar_value(B->M, B->x, c);
    return isfinite(hc) && hc >= B->threshold;
}

static int look_ok_cb(void *ctx, const double *c) { return look_ok((look_t *)ctx, c, 0); }

typedef struct {
    double u_next[MAX_DIM], v[MAX_DIM], p[MAX_DIM], phi[MAX_DIM];
    double h, q;
    int status, guarded;
} step_out_t;

static void fused_step(ModelObject *M, const double *x, const double *u_in, const double *shift,
                       step_out_t *o) {
    const int n = M->n, m = M->m;
    double u[MAX_DIM], xs[MAX_DIM], pi[MAX_DIM], Jpi[MAX_DIM * MAX_DIM], f[MAX_DIM];
    memcpy(xs, x, sizeof(double) * (size_t)n);
    if (shift)
        for (int k = 0; k < M->shift_dim; k++) xs[M->shift_index[k]] -= shift[k];
    if (M->paper) {
        policy_eval(&M->pol, xs, u, NULL, &M->scratch);
    } else {
        memcpy(u, u_in, sizeof(double) * (size_t)m);
    }
    /* rows: h and ∂h/∂(x, u) */
    double r[MAX_DIM], y[1], gr[MAX_WIDTH], g[2 * MAX_DIM];
    feat_raw(&M->bar_feat, x, u, r);
    mlp_forward(&M->bar, r, y, &M->scratch);
    mlp_row_gradient(&M->bar, &M->scratch, 0, gr);
    feat_pullback(&M->bar_feat, r, gr, g);
    M->passes[2]++;
    const double h = y[0];
    const double *dh_dx = g, *dh_du = g + n;
    dyn_value(M, x, u, f);
    /* φ */
    double *phi = o->phi;
    if (M->law_kind == 0) {
        policy_eval(&M->pol, xs, pi, Jpi, &M->scratch);
        M->passes[3]++;
        for (int i = 0; i < m; i++) {
            double s = 0.0;
            for (int j = 0; j < n; j++) s += Jpi[i * n + j] * f[j];
            phi[i] = s - M->gain * (u[i] - pi[i]);
        }
    } else {
        policy_eval(&M->pol, xs, pi, NULL, &M->scratch);
        for (int i = 0; i < m; i++) phi[i] = -M->gain * (u[i] - pi[i]);
    }
    /* p, q */
    double lf = 0.0, pphi = 0.0, pp = 0.0, phiphi = 0.0;
    for (int j = 0; j < n; j++) lf += dh_dx[j] * f[j];
    for (int i = 0; i < m; i++) {
        o->p[i] = dh_du[i];
        pphi += dh_du[i] * phi[i];
        pp += dh_du[i] * dh_du[i];
        phiphi += phi[i] * phi[i];
    }
    const double gam = M->gamma_kind == 0 ? M->gamma0 * h : M->gamma0 * (h + h * h * h);
    const double q = -(lf + pphi + gam);
    o->h = h;
    o->q = q;
    if (!isfinite(q * q + pp + phiphi)) {
        o->status = STATUS_NONFINITE;
        for (int i = 0; i < m; i++) {
            o->v[i] = 0.0;
            if (!isfinite(phi[i])) phi[i] = 0.0;
        }
    } else if (q <= 0.0) {
        o->status = STATUS_SOLVED;
        for (int i = 0; i < m; i++) o->v[i] = 0.0;
    } else if (pp <= 1e-12) {
        o->status = STATUS_INFEASIBLE;
        for (int i = 0; i < m; i++) o->v[i] = 0.0;
    } else {
        o->status = STATUS_SOLVED;
        const double scale = q / pp;
        for (int i = 0; i < m; i++) o->v[i] = dh_du[i] * scale;
    }
    double *un = o->u_next, sum = 0.0;
    for (int i = 0; i < m; i++) {
        un[i] = M->paper ? u[i] + M->dt * o->v[i] : u[i] + M->dt * (phi[i] + o->v[i]);
        sum += un[i];
    }
    if (!isfinite(sum)) memcpy(un, u, sizeof(double) * (size_t)m);
    o->guarded = 0;
    /* input-set guard (ball) */
    if (M->has_set) {
        const double *c = M->u_center;
        const double rad = M->u_radius;
        double dd = 0.0;
        for (int i = 0; i < m; i++) dd += (un[i] - c[i]) * (un[i] - c[i]);
        if (!(dd <= rad * rad)) {
            double a = 0.0, b = 0.0, cc = 0.0, st[MAX_DIM], e[MAX_DIM];
            for (int i = 0; i < m; i++) {
                e[i] = u[i] - c[i];
                st[i] = un[i] - u[i];
                a += st[i] * st[i];
                b += e[i] * st[i];
                cc += e[i] * e[i];
            }
            b *= 2.0;
            cc -= rad * rad;
            if (cc >= 0.0 || a == 0.0) {
                const double k = rad / sqrt(dd);
                for (int i = 0; i < m; i++) un[i] = c[i] + (un[i] - c[i]) * k;
            } else {
                double s = (-b + sqrt(b * b - 4.0 * a * cc)) / (2.0 * a);
                s = 0.0 > s ? 0.0 : s; /* Python min(max(s, 0), 1), NaN kept */
                s = 1.0 < s ? 1.0 : s;
                for (int i = 0; i < m; i++) un[i] = u[i] + s * st[i];
            }
            o->guarded = 1;
        }
    }
    /* barrier guard: min h(x, ·) ≥ min(0, h(x, u)) along u → u⁺ */
    if (M->barrier_guard) {
        const double thr = h < 0.0 ? h : 0.0;
        const double hv = bar_value(M, x, un);
        if (!(isfinite(hv) && hv >= thr)) {
            barrier_ctx_t B = {M, x, thr};
            double start[MAX_DIM];
            memcpy(start, u, sizeof(double) * (size_t)m);
            const double s = last_passing(M, 0, barrier_ok, &B, start, un, M->guard_bisections);
            remember(M, 0, s);
            for (int i = 0; i < m; i++) un[i] = u[i] + s * (un[i] - u[i]);
            o->guarded = 1;
        }
    }
    /* look-ahead guard: x⁺ = x + Δt F(x, u⁺) keeps h(x⁺, u⁺), h(x⁺, u_b) ≥ τ */
    if (M->lookahead_guard) {
        look_t L = {M, x, 0, 0.0, 0.0, 0, 0, 0.0};
        if (!look_predicted_safe(&L, un, 0)) {
            if (M->barrier_guard) {
                L.use_now = 1;
                L.now = h < 0.0 ? h : 0.0;
            }
            if (!look_ok(&L, M->backup, 1)) {
                memcpy(un, M->backup, sizeof(double) * (size_t)m);
            } else {
                const double s = last_passing(M, 1, look_ok_cb, &L, M->backup, un,
                                              M->lookahead_bisections);
                remember(M, 1, s);
                for (int i = 0; i < m; i++) un[i] = M->backup[i] + s * (un[i] - M->backup[i]);
            }
            o->guarded = 1;
        }
    }
}

/* ------------------------------------------------------------ Python glue */

static int read_doubles(PyObject *obj, double *dst, Py_ssize_t count, const char *what) {
    Py_buffer view;
    if (PyObject_GetBuffer(obj, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    int ok = view.itemsize == 8 && view.format && strcmp(view.format, "d") == 0 &&
             view.len == (Py_ssize_t)(count * 8);
    if (ok) memcpy(dst, view.buf, (size_t)view.len);
    PyBuffer_Release(&view);
    if (!ok) {
        PyErr_Format(PyExc_ValueError, "%s must be %zd contiguous float64 values", what, count);
        return -1;
    }
    return 0;
}

static int read_ints(PyObject *seq, int *dst, int max, int *count, const char *what) {
    PyObject *fast = PySequence_Fast(seq, what);
    if (!fast) return -1;
    Py_ssize_t k = PySequence_Fast_GET_SIZE(fast);
    if (k > max) {
        Py_DECREF(fast);
        PyErr_Format(PyExc_ValueError, "%s: at most %d entries", what, max);
        return -1;
    }
    for (Py_ssize_t i = 0; i < k; i++) {
        long v = PyLong_AsLong(PySequence_Fast_GET_ITEM(fast, i));
        if (v == -1 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
        if (v < -1000000 || v > 1000000) { /* indices and counts: far below this */
            Py_DECREF(fast);
            PyErr_Format(PyExc_ValueError, "%s: entry %ld out of range", what, v);
            return -1;
        }
        dst[i] = (int)v;
    }
    Py_DECREF(fast);
    *count = (int)k;
    return 0;
}

/* net spec: (act, [W_1 … W_L] float64 (out, in) arrays, [b_1 … b_L]) */
static int read_mlp(PyObject *spec, mlp_t *net, int backward, int f32, const char *what) {
    memset(net, 0, sizeof(*net));
    PyObject *ws, *bs;
    int act;
    if (!PyArg_ParseTuple(spec, "iOO", &act, &ws, &bs)) return -1;
    PyObject *wf = PySequence_Fast(ws, what), *bf = PySequence_Fast(bs, what);
    if (!wf || !bf) {
        Py_XDECREF(wf);
        Py_XDECREF(bf);
        return -1;
    }
    Py_ssize_t L = PySequence_Fast_GET_SIZE(wf);
    int rc = -1;
    if (L < 1 || L > MAX_LAYERS || PySequence_Fast_GET_SIZE(bf) != L || act < 0 || act > 2) {
        PyErr_Format(PyExc_ValueError, "%s: 1 to %d layers, one bias each, activation 0-2",
                     what, MAX_LAYERS);
        goto done;
    }
    net->layers = (int)L;
    net->act = act;
    net->f32 = f32;
    for (Py_ssize_t l = 0; l < L; l++) {
        PyObject *W = PySequence_Fast_GET_ITEM(wf, l);
        Py_buffer view;
        if (PyObject_GetBuffer(W, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0)
            goto done;
        int good = view.ndim == 2 && view.itemsize == 8 && strcmp(view.format, "d") == 0 &&
                   view.shape[0] <= MAX_WIDTH && view.shape[1] <= MAX_WIDTH;
        const int out = good ? (int)view.shape[0] : 0, in = good ? (int)view.shape[1] : 0;
        if (good && l == 0) net->dims[0] = in;
        if (good && net->dims[l] != in) good = 0;
        if (!good) {
            PyBuffer_Release(&view);
            PyErr_Format(PyExc_ValueError, "%s: layer %zd must be a float64 (out, in) array "
                         "chaining with the previous layer", what, l);
            goto done;
        }
        net->dims[l + 1] = out;
        const size_t count = (size_t)out * (size_t)in;
        double *Wt = backward ? malloc(sizeof(double) * count) : NULL;
        double *bias = malloc(sizeof(double) * (size_t)out);
        int failed = (backward && !Wt) || !bias ? -2 : 0;
        if (!failed)
            failed = read_doubles(PySequence_Fast_GET_ITEM(bf, l), bias, out, "bias");
        if (!failed) {
            const double *src = (const double *)view.buf;
            if (Wt)
                for (int i = 0; i < out; i++)
                    for (int j = 0; j < in; j++) Wt[(size_t)j * out + i] = src[(size_t)i * in + j];
            const int last = l == L - 1;
            failed = f32 ? load_layer32(&net->p32, (int)l, last, src, Wt, bias, out, in)
                         : load_layer64(&net->p64, (int)l, last, src, Wt, bias, out, in);
            if (failed) failed = -2;
        }
        PyBuffer_Release(&view);
        free(Wt);
        free(bias);
        if (failed) {
            if (failed == -2) PyErr_NoMemory(); /* else read_doubles set the error */
            goto done;
        }
    }
    rc = 0;
done:
    Py_DECREF(wf);
    Py_DECREF(bf);
    return rc;
}

/* feature spec: (n, m, use_u, plain, angles) */
static int read_feat(PyObject *spec, feat_t *f, int in_dim, const char *what) {
    memset(f, 0, sizeof(*f));
    PyObject *plain, *ang;
    if (!PyArg_ParseTuple(spec, "iiiOO", &f->n, &f->m, &f->use_u, &plain, &ang)) return -1;
    if (read_ints(plain, f->plain, MAX_DIM, &f->nplain, what) < 0) return -1;
    if (read_ints(ang, f->ang, MAX_DIM, &f->nang, what) < 0) return -1;
    f->dim = f->nplain + 2 * f->nang + (f->use_u ? f->m : 0);
    for (int i = 0; i < f->nplain; i++)
        if (f->plain[i] < 0 || f->plain[i] >= f->n) goto bad;
    for (int i = 0; i < f->nang; i++)
        if (f->ang[i] < 0 || f->ang[i] >= f->n) goto bad;
    if (f->dim != in_dim || f->dim > MAX_DIM || f->n > MAX_DIM / 2 || f->m > MAX_DIM / 2)
        goto bad;
    return 0;
bad:
    PyErr_Format(PyExc_ValueError, "%s: feature indices must lie in the state and give the "
                 "first layer's %d inputs", what, in_dim);
    return -1;
}

static void Model_dealloc(ModelObject *self) {
    mlp_free(&self->dyn);
    mlp_free(&self->bar);
    mlp_free(&self->pol.net);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int Model_init(ModelObject *self, PyObject *args, PyObject *kw) {
    static char *names[] = {"dynamics", "dynamics_features", "barrier", "barrier_features",
                            "policy", "policy_features", "saturation", "config", "float32",
                            NULL};
    PyObject *dyn, *dynf, *bar, *barf, *pol, *polf, *sat, *cfg;
    int f32 = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOOOO|p", names, &dyn, &dynf, &bar, &barf,
                                     &pol, &polf, &sat, &cfg, &f32))
        return -1;
    if (self->ready) {
        PyErr_SetString(PyExc_TypeError, "a Model is initialized once; build a new one");
        return -1;
    }
    mlp_free(&self->dyn);
    mlp_free(&self->bar);
    mlp_free(&self->pol.net);

    if (read_mlp(dyn, &self->dyn, 0, f32, "dynamics") < 0) return -1;
    if (read_mlp(bar, &self->bar, 1, f32, "barrier") < 0) return -1;
    if (read_mlp(pol, &self->pol.net, 1, f32, "policy") < 0) return -1;
    if (read_feat(dynf, &self->dyn_feat, self->dyn.dims[0], "dynamics features") < 0) return -1;
    if (read_feat(barf, &self->bar_feat, self->bar.dims[0], "barrier features") < 0) return -1;
    if (read_feat(polf, &self->pol.feat, self->pol.net.dims[0], "policy features") < 0) return -1;
    const int n = self->dyn_feat.n, m = self->dyn_feat.m;
    if (self->dyn.dims[self->dyn.layers] != n || self->bar.dims[self->bar.layers] != 1 ||
        self->pol.net.dims[self->pol.net.layers] != m || self->bar_feat.n != n ||
        self->bar_feat.m != m || self->pol.feat.n != n || !self->dyn_feat.use_u ||
        !self->bar_feat.use_u || self->pol.feat.use_u) {
        PyErr_SetString(PyExc_ValueError, "networks must map (x, u) -> F (n), (x, u) -> h (1), "
                        "x -> pi (m) on the same n and m");
        return -1;
    }
    self->n = n;
    self->m = m;
    /* saturation: (kind, radius, knee, fraction, keep, rest) */
    PyObject *keep, *rest;
    if (!PyArg_ParseTuple(sat, "idddOO", &self->pol.sat, &self->pol.radius, &self->pol.knee,
                          &self->pol.fraction, &keep, &rest))
        return -1;
    if (read_ints(keep, self->pol.keep, MAX_DIM, &self->pol.nkeep, "keep") < 0) return -1;
    if (read_ints(rest, self->pol.rest, MAX_DIM, &self->pol.nrest, "rest") < 0) return -1;
    int bad_sat = self->pol.sat < 0 || self->pol.sat > 2 ||
                  (self->pol.sat == SAT_PRIORITY && self->pol.nkeep + self->pol.nrest != m);
    if (self->pol.sat == SAT_PRIORITY && !bad_sat) {
        int seen[MAX_DIM] = {0};
        for (int i = 0; i < self->pol.nkeep + self->pol.nrest && !bad_sat; i++) {
            const int k = i < self->pol.nkeep ? self->pol.keep[i]
                                              : self->pol.rest[i - self->pol.nkeep];
            bad_sat = k < 0 || k >= m || seen[k]++;
        }
    }
    if (bad_sat) {
        PyErr_SetString(PyExc_ValueError, "saturation: kind 0-2; priority indices cover u once");
        return -1;
    }
    /* config: (dt, gamma0, gamma_kind, gain, law_kind, paper, has_set, center, radius,
               barrier_guard, lookahead_guard, backup, margin, guard_bisections,
               lookahead_bisections, shift_index, warm_start) */
    PyObject *center, *backup, *shift_index;
    if (!PyArg_ParseTuple(cfg, "ddidiiiOdiiOdiiOi", &self->dt, &self->gamma0, &self->gamma_kind,
                          &self->gain, &self->law_kind, &self->paper, &self->has_set, &center,
                          &self->u_radius, &self->barrier_guard, &self->lookahead_guard, &backup,
                          &self->margin, &self->guard_bisections, &self->lookahead_bisections,
                          &shift_index, &self->warm_start))
        return -1;
    if (read_doubles(center, self->u_center, m, "input-set center") < 0) return -1;
    if (read_doubles(backup, self->backup, m, "backup input") < 0) return -1;
    if (read_ints(shift_index, self->shift_index, MAX_DIM, &self->shift_dim, "shift index") < 0)
        return -1;
    for (int k = 0; k < self->shift_dim; k++)
        if (self->shift_index[k] < 0 || self->shift_index[k] >= n) {
            PyErr_SetString(PyExc_ValueError, "shift index outside the state");
            return -1;
        }
    memset(self->passes, 0, sizeof(self->passes));
    self->has_hint[0] = self->has_hint[1] = 0;
    self->ready = 1;
    return 0;
}

static int require_ready(ModelObject *self) {
    if (self->ready) return 0;
    PyErr_SetString(PyExc_RuntimeError, "Model is not initialized (its __init__ failed or "
                    "was not called)");
    return -1;
}

static PyObject *doubles_to_bytes(const double *a, int k) {
    return PyBytes_FromStringAndSize((const char *)a, (Py_ssize_t)(sizeof(double) * (size_t)k));
}

/* step(x, u, shift_or_None) -> (values, status, guarded): values the bytes of the float64
   array [u_next (m), v (m), p (m), φ (m), h, q] */
static PyObject *Model_step(ModelObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (require_ready(self) < 0) return NULL;
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "step(x, u, shift) takes 3 arguments");
        return NULL;
    }
    double x[MAX_DIM], u[MAX_DIM], shift[MAX_DIM];
    if (read_doubles(args[0], x, self->n, "x") < 0) return NULL;
    if (read_doubles(args[1], u, self->m, "u") < 0) return NULL;
    const double *sp = NULL;
    if (args[2] != Py_None) {
        if (read_doubles(args[2], shift, self->shift_dim, "shift") < 0) return NULL;
        sp = shift;
    }
    step_out_t o;
    fused_step(self, x, u, sp, &o);
    const int m = self->m;
    double packed[4 * MAX_DIM + 2];
    memcpy(packed, o.u_next, sizeof(double) * (size_t)m);
    memcpy(packed + m, o.v, sizeof(double) * (size_t)m);
    memcpy(packed + 2 * m, o.p, sizeof(double) * (size_t)m);
    memcpy(packed + 3 * m, o.phi, sizeof(double) * (size_t)m);
    packed[4 * m] = o.h;
    packed[4 * m + 1] = o.q;
    return Py_BuildValue("(Nii)", doubles_to_bytes(packed, 4 * m + 2), o.status, o.guarded);
}

/* dynamics(x, u) -> F (bytes): F_θ's value alone */
static PyObject *Model_dynamics(ModelObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (require_ready(self) < 0) return NULL;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "dynamics(x, u) takes 2 arguments");
        return NULL;
    }
    double x[MAX_DIM], u[MAX_DIM], f[MAX_DIM];
    if (read_doubles(args[0], x, self->n, "x") < 0) return NULL;
    if (read_doubles(args[1], u, self->m, "u") < 0) return NULL;
    dyn_value(self, x, u, f);
    return doubles_to_bytes(f, self->n);
}

/* barrier(x, u) -> h: h_θ's value alone */
static PyObject *Model_barrier(ModelObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (require_ready(self) < 0) return NULL;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "barrier(x, u) takes 2 arguments");
        return NULL;
    }
    double x[MAX_DIM], u[MAX_DIM];
    if (read_doubles(args[0], x, self->n, "x") < 0) return NULL;
    if (read_doubles(args[1], u, self->m, "u") < 0) return NULL;
    return PyFloat_FromDouble(bar_value(self, x, u));
}

/* policy(x, shift_or_None) -> (pi, J) bytes: π_θ and ∂π/∂x (m × n row-major) */
static PyObject *Model_policy(ModelObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (require_ready(self) < 0) return NULL;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "policy(x, shift) takes 2 arguments");
        return NULL;
    }
    double x[MAX_DIM], shift[MAX_DIM], pi[MAX_DIM], J[MAX_DIM * MAX_DIM];
    if (read_doubles(args[0], x, self->n, "x") < 0) return NULL;
    if (args[1] != Py_None) {
        if (read_doubles(args[1], shift, self->shift_dim, "shift") < 0) return NULL;
        for (int k = 0; k < self->shift_dim; k++) x[self->shift_index[k]] -= shift[k];
    }
    policy_eval(&self->pol, x, pi, J, &self->scratch);
    return Py_BuildValue("(NN)", doubles_to_bytes(pi, self->m),
                         doubles_to_bytes(J, self->m * self->n));
}

/* passes() -> (F values, h values, h gradients, π Jacobians) since creation */
static PyObject *Model_passes(ModelObject *self, PyObject *unused) {
    (void)unused;
    if (require_ready(self) < 0) return NULL;
    return Py_BuildValue("(LLLL)", self->passes[0], self->passes[1], self->passes[2],
                         self->passes[3]);
}

/* reset(): forget the guards' warm-start fractions */
static PyObject *Model_reset(ModelObject *self, PyObject *unused) {
    (void)unused;
    if (require_ready(self) < 0) return NULL;
    self->has_hint[0] = self->has_hint[1] = 0;
    Py_RETURN_NONE;
}

static PyMethodDef Model_methods[] = {
    {"reset", (PyCFunction)Model_reset, METH_NOARGS, "forget the guards' warm starts"},
    {"step", (PyCFunction)(void (*)(void))Model_step, METH_FASTCALL,
     "step(x, u, shift) -> (values bytes [u_next, v, p, phi, h, q], status, guarded)"},
    {"dynamics", (PyCFunction)(void (*)(void))Model_dynamics, METH_FASTCALL,
     "dynamics(x, u) -> F bytes"},
    {"barrier", (PyCFunction)(void (*)(void))Model_barrier, METH_FASTCALL,
     "barrier(x, u) -> h"},
    {"policy", (PyCFunction)(void (*)(void))Model_policy, METH_FASTCALL,
     "policy(x, shift) -> (pi bytes, jacobian bytes)"},
    {"passes", (PyCFunction)Model_passes, METH_NOARGS, "network passes so far"},
    {NULL, NULL, 0, NULL}};

static PyTypeObject ModelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "learning._fused_step.Model",
    .tp_basicsize = sizeof(ModelObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Model_init,
    .tp_dealloc = (destructor)Model_dealloc,
    .tp_methods = Model_methods,
    .tp_doc = "The learned filter's networks and settings, for one-call steps.",
};

static struct PyModuleDef fused_module = {PyModuleDef_HEAD_INIT, "_fused_step",
                                          "The learned ICBF filter's step in C.", -1, NULL,
                                          NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__fused_step(void) {
    if (PyType_Ready(&ModelType) < 0) return NULL;
    PyObject *mod = PyModule_Create(&fused_module);
    if (!mod) return NULL;
    Py_INCREF(&ModelType);
    if (PyModule_AddObject(mod, "Model", (PyObject *)&ModelType) < 0) {
        Py_DECREF(&ModelType);
        Py_DECREF(mod);
        return NULL;
    }
    PyModule_AddIntConstant(mod, "MAX_DIM", MAX_DIM);
    return mod;
}
