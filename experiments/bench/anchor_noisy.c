/* The Monte Carlo study of Example 3.9 under the standard conditions as a C kernel: the
   anchor of experiments/bench/noise.py (issue 42). The law and the plant of anchor.c and of
   montecarlo.numpy_study (linear tracking on the figure eight, Euler), with each scenario's
   start, measurement noise, wheel slip, actuator delay (a ring of the last commands),
   saturation and track-width/wheel-radius mismatch; the noise drawn by the generator of
   diffwmr/_noise.py (Threefry-2x32-20 of the scenario's key words, counter (step, block),
   Box–Muller), so that the runs are diffwmr's to rounding. Time outer, batch inner
   (vectorised: libmvec's sin and log). Returns each scenario's rms and max position error
   over the steps + 1 samples. float32 (study_f32), float64 with -DDOUBLE (study_f64). */
#include <math.h>
#include <stdint.h>

#ifdef DOUBLE
typedef double real;
#define SIN sin
#define LOG log
#define FLOOR floor
#define SQRT sqrt
#define STUDY study_f64
#define BITS 32
#else
typedef float real;
#define SIN sinf
#define LOG logf
#define FLOOR floorf
#define SQRT sqrtf
#define STUDY study_f32
#define BITS 24
#endif

#define MAX_SLOTS 8 /* a delay of at most 7 steps (the standard conditions: 0–6) */

static const real PI = (real)3.14159265358979, TWO_PI = (real)6.28318530717959;

static inline real cos_(real x) { return SIN(x + (real)1.57079632679490); } /* anchor.c */

static inline real wrap(real a) {
    a += PI;
    return a - TWO_PI * FLOOR(a * ((real)1 / TWO_PI)) - PI;
}

static inline uint32_t rotl(uint32_t x, int r) { return (x << r) | (x >> (32 - r)); }

/* Threefry-2x32, 20 rounds (Salmon et al. 2011; JAX's threefry_2x32). */
static inline void threefry(uint32_t k0, uint32_t k1, uint32_t c0, uint32_t c1,
                            uint32_t *o0, uint32_t *o1) {
    static const int R[2][4] = {{13, 15, 26, 6}, {17, 29, 16, 24}};
    const uint32_t ks[3] = {k0, k1, k0 ^ k1 ^ 0x1BD11BDAu};
    uint32_t x0 = c0 + ks[0], x1 = c1 + ks[1];
    for (int i = 0; i < 5; i++) {
        for (int j = 0; j < 4; j++) {
            x0 += x1;
            x1 = rotl(x1, R[i % 2][j]) ^ x0;
        }
        x0 += ks[(i + 1) % 3];
        x1 += ks[(i + 2) % 3] + (uint32_t)(i + 1);
    }
    *o0 = x0;
    *o1 = x1;
}

/* The Box–Muller pair of counter block ``block`` at step ``k`` (diffwmr._noise.normals). */
static inline void normals(uint32_t k0, uint32_t k1, uint32_t k, uint32_t block, real *z0,
                           real *z1) {
    uint32_t w0, w1;
    threefry(k0, k1, k, block, &w0, &w1);
    const real scale = (real)1 / (real)(1ull << BITS);
    const real u0 = ((real)(w0 >> (32 - BITS)) + 1) * scale;
    const real u1 = (real)(w1 >> (32 - BITS)) * scale;
    const real radius = SQRT(-2 * LOG(u0)), angle = TWO_PI * u1;
    *z0 = radius * cos_(angle);
    *z1 = radius * SIN(angle);
}

/* ref: (steps + 1) rows (x, y, phi, v, omega); sigma: measurement (3), slip (2); u_max (2);
   per scenario: start x, y, phi (overwritten with the final pose), plant L and r, delay
   (steps, at most max_delay), key words k0, k1; ring: (max_delay + 1) * 2 * n scratch. */
void STUDY(int n, int steps, real dt, real zeta, real g, real L_nom, real r_nom,
           const real *ref, const real *sigma, const real *u_max, int max_delay,
           real *restrict x, real *restrict y, real *restrict phi, const real *restrict L,
           const real *restrict r, const int *restrict delay, const uint32_t *restrict k0,
           const uint32_t *restrict k1, real *restrict ring, real *restrict rms,
           real *restrict err_max) {
    const int slots = max_delay + 1;
    for (int i = 0; i < n; i++) rms[i] = err_max[i] = 0;
    for (int i = 0; i < 2 * slots * n; i++) ring[i] = 0;
    for (int k = 0; k < steps; k++) {
        const real *q = ref + 5 * k;
        const real gain = 2 * zeta * SQRT(q[4] * q[4] + g * q[3] * q[3]);
        real *v_in = ring + 2 * (k % slots) * n, *w_in = v_in + n;
#pragma omp simd
        for (int i = 0; i < n; i++) {
            const real dx = q[0] - x[i], dy = q[1] - y[i];
            const real e2 = dx * dx + dy * dy, e = SQRT(e2);
            rms[i] += e2;
            err_max[i] = e > err_max[i] ? e : err_max[i];
            real n0, n1, n2, unused;
            normals(k0[i], k1[i], (uint32_t)k, 0, &n0, &n1);
            normals(k0[i], k1[i], (uint32_t)k, 1, &n2, &unused);
            const real xm = x[i] + sigma[0] * n0, ym = y[i] + sigma[1] * n1;
            const real pm = phi[i] + sigma[2] * n2;
            const real mx = q[0] - xm, my = q[1] - ym;
            const real c = cos_(pm), s = SIN(pm);
            const real ex = c * mx + s * my, ey = -s * mx + c * my, ep = wrap(q[2] - pm);
            v_in[i] = q[3] * cos_(ep) + gain * ex;
            w_in[i] = q[4] + g * q[3] * ey + gain * ep;
        }
        const real *slot[MAX_SLOTS]; /* slot[j]: the commands of step k - j */
        for (int j = 0; j < MAX_SLOTS; j++)
            slot[j] = ring + 2 * ((k - j % slots + slots) % slots) * n;
#pragma omp simd
        for (int i = 0; i < n; i++) {
            real v = 0, w = 0; /* the command of delay[i] steps ago: selects, not a gather */
#define PICK(j) v = delay[i] == j ? slot[j][i] : v, w = delay[i] == j ? slot[j][n + i] : w
            PICK(0); PICK(1); PICK(2); PICK(3); PICK(4); PICK(5); PICK(6); PICK(7);
            v = v > u_max[0] ? u_max[0] : (v < -u_max[0] ? -u_max[0] : v);
            w = w > u_max[1] ? u_max[1] : (w < -u_max[1] ? -u_max[1] : w);
            real n3, n4;
            normals(k0[i], k1[i], (uint32_t)k, 2, &n3, &n4);
            v *= 1 + sigma[3] * n3;
            w *= 1 + sigma[4] * n4;
            const real scale = r[i] / r_nom;
            const real v_p = scale * v, w_p = scale * w * L_nom / L[i];
            const real c = cos_(phi[i]), s = SIN(phi[i]);
            x[i] += dt * v_p * c;
            y[i] += dt * v_p * s;
            phi[i] = wrap(phi[i] + dt * w_p);
        }
    }
    const real *q = ref + 5 * steps;
    for (int i = 0; i < n; i++) {
        const real dx = q[0] - x[i], dy = q[1] - y[i];
        const real e2 = dx * dx + dy * dy, e = SQRT(e2);
        rms[i] = SQRT((rms[i] + e2) / (steps + 1));
        err_max[i] = e > err_max[i] ? e : err_max[i];
    }
}
