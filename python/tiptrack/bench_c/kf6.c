/*
 * kf6.c: a hand-written fixed-size Kalman filter in C, the yardstick of `tiptrack bench`.
 *
 * The model of the native kf_cv3d case (crates/tiptrack-py/src/bench.rs):
 *   state x = [px py pz vx vy vz], constant velocity, F = [I tI; 0 I],
 *   continuous white-noise acceleration Q = q [t^3/3 I, t^2/2 I; t^2/2 I, t I],
 *   3-D position measurement z = H x + v, H = [I 0], v ~ N(0, R),
 *   Joseph-form covariance update P <- (I - KH) P (I - KH)' + K R K'.
 *
 * It does the work tiptrack's update hands back to its callers: innovation nu, its covariance S,
 * the gain K, the NIS nu'S^-1 nu and the log-likelihood of nu (both from the Cholesky factor of
 * S, whose pivots' reciprocals are kept so that the solves multiply; K from S K' = (P H')'),
 * written to the filter's last-update fields every cycle. Like any
 * fixed-size filter written for this model, it uses H = [I 0] (P H' and H P H' are blocks of P)
 * and F = [I tI; 0 I] (F P F' as two shears); the Joseph product is formed as
 * M = (I - KH) P = P - K (H P), then M (I - KH)' + K R K' = M - M H' K' + (K R) K', upper
 * triangle, mirrored. Plain C99, no intrinsics; built by the bench with `cc -O2`.
 *
 * Entry points (ctypes): kf6_measurements (the native loop's measurement sequence), kf6_run
 * (correctness: final x, P) and kf6_bench (per-block timing, the same blocks of 64 cycles and
 * warm-up as the native Rust loop).
 */
#include <math.h>
#include <stdint.h>
#include <time.h>

#define LN_2PI 1.8378770664093454836

/* Like Rust's black_box on the update record: the compiler must produce the update of every
 * cycle (it may not drop the NIS, the log-likelihood or the gain as unused). */
#if defined(__GNUC__)
#define KEEP(p) __asm__ volatile("" : : "r"(p) : "memory")
#else
#define KEEP(p) ((void)(p))
#endif

typedef struct {
    double x[6];
    double p[6][6];
    /* the last update */
    double nu[3], s[3][3], k[6][3], nis, ll;
} kf6;

static void kf6_predict(kf6 *f, double t, double q11, double q12, double q22) {
    double (*p)[6] = f->p;
    for (int a = 0; a < 3; a++) f->x[a] += t * f->x[3 + a];
    /* P F': columns 0-2 += t * columns 3-5 */
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 3; j++) p[i][j] += t * p[i][3 + j];
    /* F (P F'): rows 0-2 += t * rows 3-5 */
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 6; j++) p[i][j] += t * p[3 + i][j];
    for (int a = 0; a < 3; a++) {
        p[a][a] += q11;
        p[a][3 + a] += q12;
        p[3 + a][a] += q12;
        p[3 + a][3 + a] += q22;
    }
    /* remove rounding asymmetry */
    for (int i = 0; i < 6; i++)
        for (int j = i + 1; j < 6; j++) {
            double m = 0.5 * (p[i][j] + p[j][i]);
            p[i][j] = m;
            p[j][i] = m;
        }
}

/* Returns 0, or -1 (filter unchanged) if S is not positive definite. */
static int kf6_update(kf6 *f, const double z[3], const double r[3][3]) {
    double (*p)[6] = f->p;
    double s[3][3], l[3][3] = {{0}}, inv[3], nu[3], k[6][3];
    for (int i = 0; i < 3; i++) {
        nu[i] = z[i] - f->x[i];
        for (int j = 0; j < 3; j++) s[i][j] = p[i][j] + r[i][j];
    }
    /* S = L L' */
    for (int j = 0; j < 3; j++) {
        double d = s[j][j];
        for (int m = 0; m < j; m++) d -= l[j][m] * l[j][m];
        if (!(d > 0.0)) return -1;
        d = sqrt(d);
        l[j][j] = d;
        inv[j] = 1.0 / d;
        for (int i = j + 1; i < 3; i++) {
            double v = s[i][j];
            for (int m = 0; m < j; m++) v -= l[i][m] * l[j][m];
            l[i][j] = v * inv[j];
        }
    }
    /* NIS = |L^-1 nu|^2, ln N(nu; 0, S) */
    double y[3], nis = 0.0;
    for (int i = 0; i < 3; i++) {
        double v = nu[i];
        for (int m = 0; m < i; m++) v -= l[i][m] * y[m];
        y[i] = v * inv[i];
        nis += y[i] * y[i];
    }
    double ll = -0.5 * (nis + 2.0 * log(l[0][0] * l[1][1] * l[2][2]) + 3.0 * LN_2PI);
    /* K' = S^-1 (P H')' : row c of K solves S k = P[c][0..3] */
    for (int c = 0; c < 6; c++) {
        double w[3];
        for (int i = 0; i < 3; i++) {
            double v = p[c][i];
            for (int m = 0; m < i; m++) v -= l[i][m] * w[m];
            w[i] = v * inv[i];
        }
        for (int i = 2; i >= 0; i--) {
            double v = w[i];
            for (int m = i + 1; m < 3; m++) v -= l[m][i] * k[c][m];
            k[c][i] = v * inv[i];
        }
    }
    for (int i = 0; i < 6; i++) f->x[i] += k[i][0] * nu[0] + k[i][1] * nu[1] + k[i][2] * nu[2];
    /* M = (I - K H) P = P - K P[0..3][.] */
    double mm[6][6], kr[6][3];
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) mm[i][j] = p[i][j] - (k[i][0] * p[0][j] + k[i][1] * p[1][j] + k[i][2] * p[2][j]);
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 3; j++) kr[i][j] = k[i][0] * r[0][j] + k[i][1] * r[1][j] + k[i][2] * r[2][j];
    /* P = M - M[.][0..3] K' + (K R) K', upper triangle, mirrored */
    for (int i = 0; i < 6; i++)
        for (int j = i; j < 6; j++) {
            double v = mm[i][j];
            for (int m = 0; m < 3; m++) v += (kr[i][m] - mm[i][m]) * k[j][m];
            p[i][j] = v;
            p[j][i] = v;
        }
    for (int i = 0; i < 3; i++) {
        f->nu[i] = nu[i];
        for (int j = 0; j < 3; j++) f->s[i][j] = s[i][j];
    }
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 3; j++) f->k[i][j] = k[i][j];
    f->nis = nis;
    f->ll = ll;
    return 0;
}

static void kf6_load(kf6 *f, const double *x, const double *p) {
    for (int i = 0; i < 6; i++) {
        f->x[i] = x[i];
        for (int j = 0; j < 6; j++) f->p[i][j] = p[6 * i + j];
    }
}

static void kf6_store(const kf6 *f, double *x, double *p) {
    for (int i = 0; i < 6; i++) {
        x[i] = f->x[i];
        for (int j = 0; j < 6; j++) p[6 * i + j] = f->p[i][j];
    }
}

static void noise(double t, double q, double *q11, double *q12, double *q22) {
    *q11 = q * t * t * t / 3.0;
    *q12 = q * t * t / 2.0;
    *q22 = q * t;
}

/* n cycles (predict over dt_s, update with zs[3i..3i+3]) from x, p (6, 36 row-major); final
 * state written back. Returns the number of rejected updates (S not PD). */
long kf6_run(const double *zs, long n, double dt_s, double q, const double *r9, double *x, double *p) {
    kf6 f;
    double r[3][3], q11, q12, q22;
    long rejected = 0;
    for (int i = 0; i < 9; i++) r[i / 3][i % 3] = r9[i];
    noise(dt_s, q, &q11, &q12, &q22);
    kf6_load(&f, x, p);
    for (long c = 0; c < n; c++) {
        kf6_predict(&f, dt_s, q11, q12, q22);
        rejected += kf6_update(&f, zs + 3 * c, r) != 0;
        KEEP(&f);
    }
    kf6_store(&f, x, p);
    return rejected;
}

static double now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

/* The native loop's timing: 4 blocks of warm-up on the first measurements, then
 * ns_out[b] = mean ns per cycle of block b (n / block blocks). Final state written back. */
long kf6_bench(const double *zs, long n, long block, double dt_s, double q, const double *r9, double *x, double *p, double *ns_out) {
    kf6 f;
    double r[3][3], q11, q12, q22;
    long rejected = 0;
    for (int i = 0; i < 9; i++) r[i / 3][i % 3] = r9[i];
    noise(dt_s, q, &q11, &q12, &q22);
    kf6_load(&f, x, p);
    long warm = 4 * block < n ? 4 * block : n;
    for (long c = 0; c < warm; c++) {
        kf6_predict(&f, dt_s, q11, q12, q22);
        rejected += kf6_update(&f, zs + 3 * c, r) != 0;
        KEEP(&f);
    }
    for (long b = 0; b < n / block; b++) {
        const double *zb = zs + 3 * b * block;
        double t0 = now_ns();
        for (long c = 0; c < block; c++) {
            kf6_predict(&f, dt_s, q11, q12, q22);
            rejected += kf6_update(&f, zb + 3 * c, r) != 0;
            KEEP(&f);
        }
        ns_out[b] = (now_ns() - t0) / (double)block;
    }
    kf6_store(&f, x, p);
    return rejected;
}

/* The native loop's measurements (bench.rs `measurements`), out[3k..3k+3] for k < n: the path
 * (50 sin t, 30 cos 0.7t, 10 t), t = k/60 s, plus +-0.1 mm of jitter from the same 64-bit LCG. */
void kf6_measurements(double *out, long n) {
    uint64_t s = 0x9E3779B97F4A7C15ull;
    for (long k = 0; k < n; k++) {
        double t = (double)k / 60.0;
        double base[3] = {50.0 * sin(t), 30.0 * cos(0.7 * t), 10.0 * t};
        for (int a = 0; a < 3; a++) {
            s = s * 6364136223846793005ull + 1442695040888963407ull;
            out[3 * k + a] = base[a] + ((double)(s >> 11) / 9007199254740992.0 - 0.5) * 0.2;
        }
    }
}
