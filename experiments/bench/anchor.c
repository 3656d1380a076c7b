/* The Example 3.9 rollout of experiments/bench/rollout.py (rollout_numpy) as a C kernel:
   the anchor the forward pass is compared with (issue 28). Time outer, batch inner, so the
   compiler vectorises the scenario loop; the reference (shared by the batch) comes
   precomputed, one row (x, y, phi, v, omega) per step. Final poses in x, y, phi; the
   position ISE (times dt) in ise. In float32 (rollout_f32), or in float64 (rollout_f64)
   when built with -DDOUBLE. */
#include <math.h>

#ifdef DOUBLE
typedef double real;
#define SIN sin
#define FLOOR floor
#define SQRT sqrt
#define ROLLOUT rollout_f64
#else
typedef float real;
#define SIN sinf
#define FLOOR floorf
#define SQRT sqrtf
#define ROLLOUT rollout_f32
#endif

static const real PI = (real)3.14159265358979, TWO_PI = (real)6.28318530717959;

/* cos x as sin(x + π/2): GCC 12 merges a sin and a cos of one argument into a sincos,
   which it does not vectorise; a sin alone it vectorises with glibc's libmvec. */
static inline real cos_(real x) { return SIN(x + (real)1.57079632679490); }

static inline real wrap(real a) {
    a += PI;
    return a - TWO_PI * FLOOR(a * ((real)1 / TWO_PI)) - PI;
}

static void step(int n, real dt, real g, real xr, real yr, real pr, real vr, real wr,
                 real gain, real *restrict x, real *restrict y, real *restrict phi,
                 real *restrict ise) {
#pragma omp simd
    for (int i = 0; i < n; i++) {
        const real dx = xr - x[i], dy = yr - y[i];
        ise[i] += dx * dx + dy * dy;
        const real c = cos_(phi[i]), s = SIN(phi[i]);
        const real ex = c * dx + s * dy, ey = -s * dx + c * dy;
        const real ep = wrap(pr - phi[i]);
        const real v = vr * cos_(ep) + gain * ex;
        const real w = wr + g * vr * ey + gain * ep;
        x[i] += dt * v * c;
        y[i] += dt * v * s;
        phi[i] = wrap(phi[i] + dt * w);
    }
}

void ROLLOUT(int n, int steps, real dt, real zeta, real g, const real *ref,
             real *restrict x, real *restrict y, real *restrict phi, real *restrict ise) {
    for (int i = 0; i < n; i++) ise[i] = 0;
    for (int k = 0; k < steps; k++) {
        const real *r = ref + 5 * k;
        const real gain = 2 * zeta * SQRT(r[4] * r[4] + g * r[3] * r[3]);
        step(n, dt, g, r[0], r[1], r[2], r[3], r[4], gain, x, y, phi, ise);
    }
    const real *r = ref + 5 * steps;
    for (int i = 0; i < n; i++) {
        const real dx = r[0] - x[i], dy = r[1] - y[i];
        ise[i] = (ise[i] + dx * dx + dy * dy) * dt;
    }
}
