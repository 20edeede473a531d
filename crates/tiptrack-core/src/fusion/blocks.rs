//! N×N block kernels of the fusion center, on nalgebra's column arrays (`m.data.0[c][r]` is
//! entry (r, c)), in place and with no views, temporaries or generic dispatch: at N = 6
//! nalgebra's general small products cost about twice these loops.

use crate::Matrix;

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
    let k = &k.data.0;
    let b = &mut b.data.0;
    let left = [b[0], b[1], b[2]];
    for (c, col) in b.iter_mut().enumerate() {
        let kc = [k[0][c], k[1][c], k[2][c]];
        for r in 0..N {
            col[r] -= left[0][r] * kc[0] + left[1][r] * kc[1] + left[2][r] * kc[2];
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
    }
}
