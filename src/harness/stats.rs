//! Summary statistics for the experiment tables.

use serde::Serialize;

/// Mean with a 95% confidence interval (Student t on the sample standard deviation).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MeanCi {
    /// Sample mean.
    pub mean: f64,
    /// `[low, high]` of the 95% interval.
    pub ci95: [f64; 2],
    /// Sample size.
    pub n: usize,
}

impl MeanCi {
    /// The mean and its 95% interval of `values` (an empty slice gives zeros).
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self {
                mean: 0.0,
                ci95: [0.0, 0.0],
                n,
            };
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        if n == 1 {
            return Self {
                mean,
                ci95: [mean, mean],
                n,
            };
        }
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let half = t_975(n - 1) * (var / n as f64).sqrt();
        Self {
            mean,
            ci95: [mean - half, mean + half],
            n,
        }
    }
}

/// The 97.5% quantile of Student's t with `df` degrees of freedom: a table up to
/// df 10, then the Cornish-Fisher expansion around the normal quantile (within 0.01%).
pub fn t_975(df: usize) -> f64 {
    let z = 1.959_963_984_540_054_f64;
    match df {
        0 => f64::INFINITY,
        1..=10 => [
            12.706_205, 4.302_653, 3.182_446, 2.776_445, 2.570_582, 2.446_912, 2.364_624,
            2.306_004, 2.262_157, 2.228_139,
        ][df - 1],
        _ => {
            let d = df as f64;
            z + (z.powi(3) + z) / (4.0 * d)
                + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * d * d)
                + (3.0 * z.powi(7) + 19.0 * z.powi(5) + 17.0 * z.powi(3) - 15.0 * z)
                    / (384.0 * d.powi(3))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_quantiles_match_tables() {
        // Exact values from standard t tables.
        for (df, exact) in [
            (3, 3.182446),
            (5, 2.570582),
            (10, 2.228139),
            (30, 2.042272),
            (199, 1.971957),
        ] {
            let got = t_975(df);
            assert!(
                (got - exact).abs() / exact < 3e-3,
                "df {df}: {got} vs {exact}"
            );
        }
    }

    #[test]
    fn interval_by_hand() {
        // mean 2, sample sd 1 (values 1, 2, 3), n 3: half width t(2) * 1/sqrt(3).
        let m = MeanCi::of(&[1.0, 2.0, 3.0]);
        assert_eq!(m.mean, 2.0);
        let half = 4.302653 / 3f64.sqrt();
        assert!((m.ci95[1] - 2.0 - half).abs() < 1e-9);
        assert_eq!(MeanCi::of(&[5.0]).ci95, [5.0, 5.0]);
    }
}
