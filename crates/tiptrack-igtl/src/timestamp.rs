//! The header's TIME_STAMP: unsigned 32.32 fixed point, seconds since 1970-01-01 UTC in the upper
//! 32 bits and the fraction of a second (units of 2^-32 s) in the lower 32; 0 means "unused".
//! Spec: timestamp.md.
//!
//! Conversion rules, chosen so that nanoseconds survive a round trip exactly:
//! - ns → wire: `seconds = ns / 10^9`, `fraction = round((ns % 10^9) · 2^32 / 10^9)` (half up).
//!   The largest remainder, 999 999 999 ns, gives 4 294 967 291.7 → …292 < 2^32, so the fraction
//!   never carries into the seconds.
//! - wire → ns: `ns = seconds · 10^9 + round(fraction · 10^9 / 2^32)` (half up). A fraction near
//!   2^32 may round to 10^9 ns, which simply lands on the next second.
//! - ns → wire → ns is the identity: one fraction step is 0.233 ns, so the first rounding moves
//!   the value by at most 0.117 ns and the second rounding returns the original integer.
//! - wire → ns → wire is not (2^32 fractions map onto 10^9 ns); it is off by at most 3 fraction
//!   steps (0.7 ns).
//!
//! The C++ library (`igtl_nanosec_to_frac` / `igtl_frac_to_nanosec`, ported by pyigtl) uses a
//! bitwise approximation instead: its fraction is up to 36 steps (8.4 ns) below the exact value,
//! and its read-back of our fraction is off by up to 9 ns. Irrelevant for tracking (clocks jitter
//! by µs), but cross-implementation tests must compare timestamps with a 10 ns tolerance.

use crate::error::EncodeError;

const NS_PER_S: u64 = 1_000_000_000;

/// Largest representable instant, in ns: the end of second 2^32 - 1 (in 2106).
pub const MAX_NANOS: i64 = (u32::MAX as i64) * 1_000_000_000 + 999_999_999;

/// A header timestamp, kept as the raw 64-bit wire value so decoding never loses information.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Timestamp(pub u64);

impl Timestamp {
    /// The spec's "timestamp unused" value.
    pub const UNSET: Timestamp = Timestamp(0);

    pub fn from_parts(seconds: u32, fraction: u32) -> Self {
        Timestamp(((seconds as u64) << 32) | fraction as u64)
    }

    pub fn seconds(self) -> u32 {
        (self.0 >> 32) as u32
    }

    pub fn fraction(self) -> u32 {
        self.0 as u32
    }

    pub fn is_unset(self) -> bool {
        self.0 == 0
    }

    /// From integer nanoseconds since the Unix epoch; fails outside `0 ..= MAX_NANOS`, which the
    /// unsigned 32-bit seconds field cannot hold.
    pub fn from_nanos(nanos: i64) -> Result<Self, EncodeError> {
        if !(0..=MAX_NANOS).contains(&nanos) {
            return Err(EncodeError::TimestampOutOfRange { nanos });
        }
        let ns = nanos as u64;
        let (secs, rem) = (ns / NS_PER_S, ns % NS_PER_S);
        // rem < 2^30, so rem · 2^32 < 2^62 fits in u64.
        let frac = ((rem << 32) + NS_PER_S / 2) / NS_PER_S;
        Ok(Timestamp::from_parts(secs as u32, frac as u32))
    }

    /// To integer nanoseconds since the Unix epoch. Always fits: at most ~4.3·10^18 < i64::MAX.
    pub fn to_nanos(self) -> i64 {
        // fraction · 10^9 < 2^62, no overflow.
        let frac_ns = ((self.fraction() as u64) * NS_PER_S + (1 << 31)) >> 32;
        (self.seconds() as u64 * NS_PER_S + frac_ns) as i64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_values() {
        let t = Timestamp::from_nanos(1_700_000_000_500_000_000).unwrap();
        assert_eq!((t.seconds(), t.fraction()), (1_700_000_000, 0x8000_0000));
        assert_eq!(t.to_nanos(), 1_700_000_000_500_000_000);
        assert_eq!(Timestamp::from_nanos(0).unwrap(), Timestamp::UNSET);
        assert_eq!(Timestamp::from_nanos(MAX_NANOS).unwrap().to_nanos(), MAX_NANOS);
        assert!(Timestamp::from_nanos(-1).is_err());
        assert!(Timestamp::from_nanos(MAX_NANOS + 1).is_err());
        // Largest fraction rounds up into the next second when read back.
        assert_eq!(Timestamp::from_parts(5, u32::MAX).to_nanos(), 6_000_000_000);
    }

    #[test]
    fn nanos_round_trip_exhaustive_edges() {
        for rem in (0..2000).chain(999_998_000..1_000_000_000) {
            let ns = 1_234 * 1_000_000_000 + rem;
            assert_eq!(Timestamp::from_nanos(ns).unwrap().to_nanos(), ns, "ns = {ns}");
        }
    }

    /// The C++/pyigtl approximation, to bound how far apart we are.
    fn upstream_nanosec_to_frac(mut ns: u64) -> u32 {
        let (mut base, mut mask, mut r) = (1_000_000_000u64, 0x8000_0000u32, 0u32);
        while mask != 0 {
            base = (base + 1) >> 1;
            if ns >= base {
                r |= mask;
                ns -= base;
            }
            mask >>= 1;
        }
        r
    }

    #[test]
    fn close_to_upstream_approximation() {
        for ns in (0..1_000_000_000u64).step_by(7_777_777) {
            let ours = Timestamp::from_nanos(ns as i64).unwrap().fraction() as i64;
            let theirs = upstream_nanosec_to_frac(ns) as i64;
            assert!((ours - theirs).abs() <= 40, "ns {ns}: ours {ours} upstream {theirs}");
        }
    }
}
