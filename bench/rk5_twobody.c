/* Baseline for bench_integrator.py: the same float32 Cash-Karp RK5 two-body step as the
 * numba kernel (plain setting, D = 2, no truncation tracking), lanes outer, steps inner.
 * Build: gcc -O2 -fno-fast-math -ffp-contract=off -o rk5 rk5_twobody.c -lm
 * Usage: rk5 LANES STEPS DT A(36 floats) B(6) -- prints checksum and lane-steps/s
 * Coefficients are passed on the command line so they are the exact float32 values of
 * rfm_server.precision.integrators.tableau(np.float32).
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

int main(int argc, char **argv) {
    if (argc < 4 + 36 + 6) { fprintf(stderr, "usage\n"); return 2; }
    long L = atol(argv[1]), N = atol(argv[2]);
    float dt = strtof(argv[3], NULL);
    float A[6][6], B[6];
    for (int i = 0; i < 36; i++) A[i / 6][i % 6] = strtof(argv[4 + i], NULL);
    for (int i = 0; i < 6; i++) B[i] = strtof(argv[40 + i], NULL);
    const float mu = 1.0f;
    double check = 0.0;
    struct timespec t0, t1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long lane = 0; lane < L; lane++) {
        float ang = 0.1f * (float)lane;
        float x0 = 40.0f * cosf(ang), x1 = 40.0f * sinf(ang);
        float u0 = -0.158f * sinf(ang), u1 = 0.158f * cosf(ang);
        float kx[6][2], ku[6][2];
        for (long n = 0; n < N; n++) {
            for (int i = 0; i < 6; i++) {
                float xs0 = x0, xs1 = x1, us0 = u0, us1 = u1;
                if (i > 0) {
                    float ax0 = A[i][0] * kx[0][0], ax1 = A[i][0] * kx[0][1];
                    float au0 = A[i][0] * ku[0][0], au1 = A[i][0] * ku[0][1];
                    for (int j = 1; j < i; j++) {
                        ax0 = ax0 + A[i][j] * kx[j][0]; ax1 = ax1 + A[i][j] * kx[j][1];
                        au0 = au0 + A[i][j] * ku[j][0]; au1 = au1 + A[i][j] * ku[j][1];
                    }
                    xs0 = x0 + dt * ax0; xs1 = x1 + dt * ax1;
                    us0 = u0 + dt * au0; us1 = u1 + dt * au1;
                }
                float r2 = xs0 * xs0 + xs1 * xs1;
                float rn = sqrtf(r2);
                float g = -((mu / r2) / rn);
                kx[i][0] = us0; kx[i][1] = us1;
                ku[i][0] = g * xs0; ku[i][1] = g * xs1;
            }
            /* Cash-Karp b2 = b5 = 0 */
            float ix0 = B[0] * kx[0][0], ix1 = B[0] * kx[0][1];
            float iu0 = B[0] * ku[0][0], iu1 = B[0] * ku[0][1];
            const int bj[3] = {2, 3, 5};
            for (int jj = 0; jj < 3; jj++) {
                int j = bj[jj];
                ix0 = ix0 + B[j] * kx[j][0]; ix1 = ix1 + B[j] * kx[j][1];
                iu0 = iu0 + B[j] * ku[j][0]; iu1 = iu1 + B[j] * ku[j][1];
            }
            x0 = x0 + dt * ix0; x1 = x1 + dt * ix1;
            u0 = u0 + dt * iu0; u1 = u1 + dt * iu1;
        }
        check += (double)x0 + (double)x1 + (double)u0 + (double)u1;
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double el = (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
    printf("%.17g %.6g\n", check, (double)L * (double)N / el);
    return 0;
}
