//! Categorical sampling from model probabilities with the search's own RNG.
//!
//! Rows need not sum exactly to 1 (float error); they are renormalized. A row with a negative or
//! non-finite entry, or with zero mass, is a bad model response.

use rand::Rng;

use super::error::PlannerError;

/// Validates one probability row and returns it as f64 weights with their sum.
pub(crate) fn weights(row: &[f32], what: &str) -> Result<(Vec<f64>, f64), PlannerError> {
    let mut sum = 0.0f64;
    let mut w = Vec::with_capacity(row.len());
    for (i, &p) in row.iter().enumerate() {
        if !p.is_finite() || p < 0.0 {
            return Err(PlannerError::Response(format!(
                "{what}: probability {p} at code {i} is negative or not finite"
            )));
        }
        sum += p as f64;
        w.push(p as f64);
    }
    if sum.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
        return Err(PlannerError::Response(format!("{what}: row has zero mass")));
    }
    Ok((w, sum))
}

/// Index drawn with probability w[i]/total; never returns a zero-weight index.
fn draw(rng: &mut impl Rng, w: &[f64], total: f64) -> usize {
    let u = rng.random::<f64>() * total;
    let mut acc = 0.0;
    let mut last = 0;
    for (i, &x) in w.iter().enumerate() {
        if x > 0.0 {
            acc += x;
            last = i;
            if u < acc {
                return i;
            }
        }
    }
    // u landed on the rounding gap at the end: the last positive entry.
    last
}

/// Up to `count` distinct codes by sequential renormalized sampling (what `torch.multinomial`
/// without replacement does); fewer when the row has fewer codes with mass.
pub(crate) fn without_replacement(
    rng: &mut impl Rng,
    row: &[f32],
    count: usize,
    what: &str,
) -> Result<Vec<u32>, PlannerError> {
    let (mut w, _) = weights(row, what)?;
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        // Re-summed each draw so that removed mass leaves no rounding residue.
        let total: f64 = w.iter().sum();
        if total <= 0.0 {
            break;
        }
        let i = draw(rng, &w, total);
        w[i] = 0.0;
        out.push(i as u32);
    }
    Ok(out)
}

/// `count` codes drawn independently (with replacement).
pub(crate) fn with_replacement(
    rng: &mut impl Rng,
    row: &[f32],
    count: usize,
    what: &str,
) -> Result<Vec<u32>, PlannerError> {
    let (w, total) = weights(row, what)?;
    Ok((0..count).map(|_| draw(rng, &w, total) as u32).collect())
}

/// The most likely code (lowest index on ties).
pub(crate) fn argmax(row: &[f32], what: &str) -> Result<u32, PlannerError> {
    let (w, _) = weights(row, what)?;
    let mut best = 0;
    for (i, &x) in w.iter().enumerate() {
        if x > w[best] {
            best = i;
        }
    }
    Ok(best as u32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn without_replacement_is_distinct_and_skips_zero_mass() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let row = [0.5, 0.0, 0.25, 0.25];
        for _ in 0..50 {
            let c = without_replacement(&mut rng, &row, 4, "t").unwrap();
            assert_eq!(c.len(), 3);
            assert!(!c.contains(&1));
            let mut s = c.clone();
            s.sort();
            s.dedup();
            assert_eq!(s.len(), 3);
        }
    }

    /// Pearson's chi-square of observed counts against expected probabilities.
    fn chi_square(
        counts: &[(Vec<u32>, f64)],
        seen: &std::collections::HashMap<Vec<u32>, u32>,
    ) -> f64 {
        let n: u32 = seen.values().sum();
        let mut x2 = 0.0;
        for (key, p) in counts {
            let e = p * n as f64;
            let o = *seen.get(key).unwrap_or(&0) as f64;
            x2 += (o - e).powi(2) / e;
        }
        let unexpected: u32 = seen
            .iter()
            .filter(|(k, _)| !counts.iter().any(|(c, _)| c == *k))
            .map(|(_, v)| *v)
            .sum();
        assert_eq!(unexpected, 0, "draws outside the support: {seen:?}");
        x2
    }

    #[test]
    fn without_replacement_draws_ordered_pairs_with_sequential_probabilities() {
        // Sequential renormalized sampling of 2 codes from [0.5, 0, 0.25, 0.25]: P(a, b) =
        // p_a · p_b / (1 − p_a). Picking in index order, or uniformly, would fail this.
        let row = [0.5, 0.0, 0.25, 0.25];
        let expected = vec![
            (vec![0, 2], 0.25),
            (vec![0, 3], 0.25),
            (vec![2, 0], 1.0 / 6.0),
            (vec![2, 3], 1.0 / 12.0),
            (vec![3, 0], 1.0 / 6.0),
            (vec![3, 2], 1.0 / 12.0),
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut seen = std::collections::HashMap::new();
        for _ in 0..12_000 {
            let c = without_replacement(&mut rng, &row, 2, "t").unwrap();
            *seen.entry(c).or_insert(0u32) += 1;
        }
        // 5 degrees of freedom: P(χ² > 20.5) = 0.001.
        let x2 = chi_square(&expected, &seen);
        assert!(x2 < 20.5, "chi-square {x2} for {seen:?}");
    }

    #[test]
    fn with_replacement_follows_the_probabilities() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let c = with_replacement(&mut rng, &[0.8, 0.2, 0.0], 20_000, "t").unwrap();
        let ones = c.iter().filter(|&&x| x == 1).count() as f64 / 20_000.0;
        assert!((ones - 0.2).abs() < 0.02, "{ones}");
        assert!(!c.contains(&2));
    }

    #[test]
    fn bad_rows_are_rejected() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        assert!(with_replacement(&mut rng, &[0.0, 0.0], 1, "t").is_err());
        assert!(with_replacement(&mut rng, &[f32::NAN, 1.0], 1, "t").is_err());
        assert!(without_replacement(&mut rng, &[-0.1, 1.0], 1, "t").is_err());
        assert_eq!(argmax(&[0.1, 0.6, 0.3], "t").unwrap(), 1);
    }
}
