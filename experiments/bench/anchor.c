/* The Example 3.9 rollout of experiments/bench/rollout.py (rollout_numpy) as a C kernel:
   the anchor the forward pass is compared with (issue 28). Time outer, batch inner, so the
   compiler vectorises the scenario loop; the reference (shared by the batch) comes
   precomputed, one row (x, y, phi, v, omega) per step. Final poses in x, y, phi; the
   position ISE (times dt) in ise. */
#include <math.h>

static const float PI = 3.14159265358979f, TWO_PI = 6.28318530717959f;

/* cos x as sin(x + π/2): GCC 12 merges a sinf and a cosf of one argument into a sincosf,
   which it does not vectorise; a sinf alone it vectorises with glibc's libmvec. */
static inline float cos_(float x) { return sinf(x + 1.57079632679490f); }

static inline float wrap(float a) {
    a += PI;
    return a - TWO_PI * floorf(a * (1.0f / TWO_PI)) - PI;
}

static void step(int n, float dt, float g, float xr, float yr, float pr, float vr, float wr,
                 float gain, float *restrict x, float *restrict y, float *restrict phi,
                 float *restrict ise) {
#pragma omp simd
    for (int i = 0; i < n; i++) {
        const float dx = xr - x[i], dy = yr - y[i];
        ise[i] += dx * dx + dy * dy;
        const float c = cos_(phi[i]), s = sinf(phi[i]);
        const float ex = c * dx + s * dy, ey = -s * dx + c * dy;
        const float ep = wrap(pr - phi[i]);
        const float v = vr * cos_(ep) + gain * ex;
        const float w = wr + g * vr * ey + gain * ep;
        x[i] += dt * v * c;
        y[i] += dt * v * s;
        phi[i] = wrap(phi[i] + dt * w);
    }
}

void rollout_f32(int n, int steps, float dt, float zeta, float g, const float *ref,
                 float *restrict x, float *restrict y, float *restrict phi,
                 float *restrict ise) {
    for (int i = 0; i < n; i++) ise[i] = 0.0f;
    for (int k = 0; k < steps; k++) {
        const float *r = ref + 5 * k;
        const float gain = 2.0f * zeta * sqrtf(r[4] * r[4] + g * r[3] * r[3]);
        step(n, dt, g, r[0], r[1], r[2], r[3], r[4], gain, x, y, phi, ise);
    }
    const float *r = ref + 5 * steps;
    for (int i = 0; i < n; i++) {
        const float dx = r[0] - x[i], dy = r[1] - y[i];
        ise[i] = (ise[i] + dx * dx + dy * dy) * dt;
    }
}
