//! N×N block kernels of the fusion center (the BLUE's block Cholesky, the joint covariance's
//! position updates), on nalgebra's column arrays (`m.data.0[c][r]` is entry (r, c)), with no
//! views, temporaries or generic dispatch.

use crate::{Matrix, Vector};

/// B ← (I − KH) B = B − K B_top for H = [I₃ 0] (B_top: B's first 3 rows).
pub(crate) fn sub_gain_rows<const N: usize>(b: &mut Matrix<N, N>, k: &Matrix<N, 3>) {
    let k = &k.data.0;
    for col in b.data.0.iter_mut() {
        let top = [col[0], col[1], col[2]];
        for r in 0..N {
            col[r] -= k[0][r] * top[0] + k[1][r] * top[1] + k[2][r] * top[2];
        }
    }
}

/// B ← B (I − KH)' = B − B_left K' for H = [I₃ 0] (B_left: B's first 3 columns).
pub(crate) fn sub_gain_cols<const N: usize>(b: &mut Matrix<N, N>, k: &Matrix<N, 3>) {
    let d = &b.data.0;
    let left = [d[0], d[1], d[2]];
    sub_outer_gain(b, &left, k);
}

/// B ← B − W K' for N×3 W (given by its columns) and K.
// Not inlined: inlined into the joint covariance's update it compiled to 40 % more instructions
// (replay_events 60: update_sensor_position_r 8.1M against 2.1M + 2.4M + 1.2M).
#[inline(never)]
pub(crate) fn sub_outer_gain<const N: usize>(b: &mut Matrix<N, N>, w: &[[f64; N]; 3], k: &Matrix<N, 3>) {
    let k = &k.data.0;
    for (c, col) in b.data.0.iter_mut().enumerate() {
        let kc = [k[0][c], k[1][c], k[2][c]];
        for r in 0..N {
            col[r] -= w[0][r] * kc[0] + w[1][r] * kc[1] + w[2][r] * kc[2];
        }
    }
}

/// The columns of B_left − K R (N×3), B_left: B's first 3 columns.
#[inline(never)]
pub(crate) fn left_minus_gain_r<const N: usize>(b: &Matrix<N, N>, k: &Matrix<N, 3>, r: &Matrix<3, 3>) -> [[f64; N]; 3] {
    let (b, k, r) = (&b.data.0, &k.data.0, &r.data.0);
    let mut w = [b[0], b[1], b[2]];
    for (c, wc) in w.iter_mut().enumerate() {
        for row in 0..N {
            wc[row] -= k[0][row] * r[c][0] + k[1][row] * r[c][1] + k[2][row] * r[c][2];
        }
    }
    w
}

/// Lower Cholesky factor of a symmetric N×N block (its lower triangle is read), column by column
/// as nalgebra's `Cholesky::new`; `None` if a pivot is not positive.
pub(crate) fn chol_lower<const N: usize>(s: &Matrix<N, N>) -> Option<Matrix<N, N>> {
    let mut l = s.data.0;
    for j in 0..N {
        for k in 0..j {
            let f = l[k][j];
            let (lk, lj) = (l[k], &mut l[j]);
            for i in j..N {
                lj[i] -= f * lk[i];
            }
        }
        let d = l[j][j];
        if !(d > 0.0) {
            return None;
        }
        let d = d.sqrt();
        l[j][j] = d;
        for i in (j + 1)..N {
            l[j][i] /= d;
        }
        for i in 0..j {
            l[j][i] = 0.0;
        }
    }
    Some(Matrix::<N, N>::from_data(nalgebra::ArrayStorage(l)))
}

/// X with X L' = R, L lower triangular (X' = L⁻¹R'): column j of X is (R_j − Σ_k<j L_jk X_k) / L_jj,
/// whole-column updates that vectorize, where a forward substitution on R' would run along rows.
pub(crate) fn solve_lower_right<const N: usize>(l: &Matrix<N, N>, r: &Matrix<N, N>) -> Matrix<N, N> {
    let l = &l.data.0;
    let mut x = r.data.0;
    for j in 0..N {
        for k in 0..j {
            let (f, xk) = (l[k][j], x[k]);
            for row in 0..N {
                x[j][row] -= f * xk[row];
            }
        }
        let d = l[j][j];
        for v in x[j].iter_mut() {
            *v /= d;
        }
    }
    Matrix::<N, N>::from_data(nalgebra::ArrayStorage(x))
}

/// X with L' X = R, L lower triangular (back substitution).
pub(crate) fn tr_solve_lower<const N: usize>(l: &Matrix<N, N>, r: &Matrix<N, N>) -> Matrix<N, N> {
    let l = &l.data.0;
    let mut x = r.data.0;
    for xc in x.iter_mut() {
        for i in (0..N).rev() {
            let mut v = xc[i];
            for k in (i + 1)..N {
                v -= l[i][k] * xc[k];
            }
            xc[i] = v / l[i][i];
        }
    }
    Matrix::<N, N>::from_data(nalgebra::ArrayStorage(x))
}

/// x with L x = d, L lower triangular.
pub(crate) fn solve_lower_vec<const N: usize>(l: &Matrix<N, N>, d: &Vector<N>) -> Vector<N> {
    let l = &l.data.0;
    let mut x = d.data.0[0];
    for i in 0..N {
        let xi = x[i] / l[i][i];
        x[i] = xi;
        for k in (i + 1)..N {
            x[k] -= xi * l[i][k];
        }
    }
    Vector::<N>::from_data(nalgebra::ArrayStorage([x]))
}

/// acc ← acc − A A' = acc − Σ_k a_k a_k' over the columns a_k of A (contiguous column updates
/// that vectorize). Entries (r, c) and (c, r) are the same sums in the same order, so a symmetric
/// acc stays exactly symmetric.
pub(crate) fn sub_outer_self<const N: usize>(acc: &mut Matrix<N, N>, a: &Matrix<N, N>) {
    let (a, acc) = (&a.data.0, &mut acc.data.0);
    for ak in a {
        for (out, &f) in acc.iter_mut().zip(ak) {
            for r in 0..N {
                out[r] -= f * ak[r];
            }
        }
    }
}

/// acc ← acc − A B' (column c of A B' is Σ_k B[c, k] · A's column k).
pub(crate) fn sub_mul_tr<const N: usize>(acc: &mut Matrix<N, N>, a: &Matrix<N, N>, b: &Matrix<N, N>) {
    let (a, b, acc) = (&a.data.0, &b.data.0, &mut acc.data.0);
    for (c, out) in acc.iter_mut().enumerate() {
        for k in 0..N {
            let f = b[k][c];
            for r in 0..N {
                out[r] -= f * a[k][r];
            }
        }
    }
}

/// acc ← acc − A' B (entry (r, c) is A's column r · B's column c).
pub(crate) fn sub_tr_mul<const N: usize>(acc: &mut Matrix<N, N>, a: &Matrix<N, N>, b: &Matrix<N, N>) {
    let (a, b, acc) = (&a.data.0, &b.data.0, &mut acc.data.0);
    for (out, bc) in acc.iter_mut().zip(b) {
        for (o, ar) in out.iter_mut().zip(a) {
            let mut s = 0.0;
            for k in 0..N {
                s += ar[k] * bc[k];
            }
            *o -= s;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::Position;

    fn m(seed: usize) -> Matrix<6, 6> {
        Matrix::<6, 6>::from_fn(|i, j| ((i * 7 + j * 3 + seed) % 11) as f64 - 5.0 + if i == j { 9.0 } else { 0.0 })
    }

    #[test]
    fn gain_kernels_apply_i_minus_kh() {
        let b = m(1);
        let k = Matrix::<6, 3>::from_fn(|i, j| ((i + 2 * j) % 5) as f64 * 0.3 - 0.4);
        let a = Matrix::<6, 6>::identity() - k * Position::matrix::<6>();
        let (mut rows, mut cols) = (b, b);
        sub_gain_rows(&mut rows, &k);
        sub_gain_cols(&mut cols, &k);
        assert!((rows - a * b).abs().max() < 1e-12 && (cols - b * a.transpose()).abs().max() < 1e-12);
        let r = Matrix::<3, 3>::new(0.5, 0.1, 0.0, 0.1, 0.4, 0.05, 0.0, 0.05, 0.3);
        let w = left_minus_gain_r(&b, &k, &r);
        let want = b.fixed_columns::<3>(0) - k * r;
        assert!((Matrix::<6, 3>::from_fn(|i, j| w[j][i]) - want).abs().max() < 1e-12);
        let mut out = b;
        sub_outer_gain(&mut out, &w, &k);
        assert!((out - (b - want * k.transpose())).abs().max() < 1e-12);
    }

    #[test]
    fn kernels_equal_nalgebra() {
        let (a, b, c) = (m(1), m(2), m(3));
        let close = |x: Matrix<6, 6>, y: Matrix<6, 6>| (x - y).abs().max() < 1e-12 * y.abs().max();
        let mut acc = c;
        sub_mul_tr(&mut acc, &a, &b);
        assert!(close(acc, c - a * b.transpose()));
        let mut acc = c;
        sub_tr_mul(&mut acc, &a, &b);
        assert!(close(acc, c - a.transpose() * b));
        let mut acc = c;
        sub_outer_self(&mut acc, &a);
        assert!(close(acc, c - a * a.transpose()));
        let v = Vector::<6>::from_fn(|i, _| i as f64 - 2.0);
        let s = a * a.transpose();
        let l = chol_lower(&s).unwrap();
        assert!(close(l * l.transpose(), s));
        assert!(close(solve_lower_right(&l, &b) * l.transpose(), b));
        assert!(close(l.transpose() * tr_solve_lower(&l, &b), b));
        assert!((l * solve_lower_vec(&l, &v) - v).abs().max() < 1e-12);
        assert!(chol_lower(&(-s)).is_none());
    }
}
