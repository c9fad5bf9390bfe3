//! Comparison metrics: relative L2, max-abs, cosine (CRN-SPEC checks and fidelity reports).

/// How far a candidate is from a reference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Comparison {
    /// ‖a − r‖₂ / ‖r‖₂ (‖a − r‖₂ itself when the reference is all zero).
    pub rel_l2: f64,
    /// max |a − r|.
    pub max_abs: f64,
    /// Index of the element with the largest absolute error.
    pub argmax: usize,
    /// a·r / (‖a‖‖r‖); 1 when both are zero.
    pub cosine: f64,
    /// ‖r‖₂.
    pub ref_norm: f64,
    /// Elements compared.
    pub len: usize,
}

/// Compares `candidate` against `reference` (same length required).
pub fn compare(candidate: &[f32], reference: &[f64]) -> Comparison {
    assert_eq!(candidate.len(), reference.len(), "compare: length mismatch");
    let (mut num, mut den, mut dot, mut na) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut max_abs, mut argmax) = (0.0f64, 0usize);
    for (i, (&a, &r)) in candidate.iter().zip(reference).enumerate() {
        let a = a as f64;
        let e = a - r;
        num += e * e;
        den += r * r;
        dot += a * r;
        na += a * a;
        if e.abs() > max_abs || e.is_nan() {
            max_abs = e.abs();
            argmax = i;
        }
    }
    let rel_l2 = if den > 0.0 { (num / den).sqrt() } else { num.sqrt() };
    let cosine = if na == 0.0 && den == 0.0 { 1.0 } else { dot / (na.sqrt() * den.sqrt()) };
    Comparison { rel_l2, max_abs, argmax, cosine, ref_norm: den.sqrt(), len: candidate.len() }
}

impl std::fmt::Display for Comparison {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "rel_l2 {:.3e}  max_abs {:.3e} (at {})  cosine {:.9}  |ref| {:.3e}  n {}",
            self.rel_l2, self.max_abs, self.argmax, self.cosine, self.ref_norm, self.len
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_worked() {
        let c = compare(&[1.0, 2.0, 2.0], &[1.0, 2.0, 3.0]);
        assert!((c.rel_l2 - 1.0 / 14f64.sqrt()).abs() < 1e-12);
        assert_eq!((c.max_abs, c.argmax), (1.0, 2));
        let c = compare(&[0.0, 0.0], &[0.0, 0.0]);
        assert_eq!((c.rel_l2, c.cosine), (0.0, 1.0));
        let c = compare(&[f32::NAN], &[1.0]);
        assert!(c.rel_l2.is_nan());
    }
}
