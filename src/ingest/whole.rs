//! Whole numbers as JSON writers write them: an integer, or a float without a fraction
//! (`3.0`, from numpy's float arrays, pandas' integer columns with a null, JavaScript),
//! below 2⁵³ where a float still tells neighbouring integers apart. Used where the formats
//! read a count or an id (an MCAP JSON step's `episode` and `t`, a seed), as the JSON
//! formats read an episode index; anything else is refused saying what was expected.

use serde::de::{self, Deserializer, Visitor};

/// 2⁵³: from here a float no longer tells neighbouring integers apart.
const EXACT: f64 = 9_007_199_254_740_992.0;

/// A whole number ≥ 0 (`u64`).
pub(crate) fn unsigned<'de, D: Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
    struct V;
    impl Visitor<'_> for V {
        type Value = u64;
        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("a whole number ≥ 0")
        }
        fn visit_u64<E: de::Error>(self, v: u64) -> Result<u64, E> {
            Ok(v)
        }
        fn visit_i64<E: de::Error>(self, v: i64) -> Result<u64, E> {
            u64::try_from(v).map_err(|_| E::invalid_value(de::Unexpected::Signed(v), &self))
        }
        fn visit_f64<E: de::Error>(self, v: f64) -> Result<u64, E> {
            if v >= 0.0 && v.fract() == 0.0 && v < EXACT {
                Ok(v as u64)
            } else {
                Err(E::invalid_value(de::Unexpected::Float(v), &self))
            }
        }
    }
    d.deserialize_any(V)
}

/// An optional whole number from −2⁶³ to 2⁶³ − 1 (`i64`; a float only below 2⁵³ in size).
pub(crate) fn signed_or_null<'de, D: Deserializer<'de>>(d: D) -> Result<Option<i64>, D::Error> {
    struct V;
    impl Visitor<'_> for V {
        type Value = Option<i64>;
        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("a whole number from -2^63 to 2^63 - 1, or null")
        }
        fn visit_unit<E: de::Error>(self) -> Result<Option<i64>, E> {
            Ok(None)
        }
        fn visit_none<E: de::Error>(self) -> Result<Option<i64>, E> {
            Ok(None)
        }
        fn visit_i64<E: de::Error>(self, v: i64) -> Result<Option<i64>, E> {
            Ok(Some(v))
        }
        fn visit_u64<E: de::Error>(self, v: u64) -> Result<Option<i64>, E> {
            i64::try_from(v)
                .map(Some)
                .map_err(|_| E::invalid_value(de::Unexpected::Unsigned(v), &self))
        }
        fn visit_f64<E: de::Error>(self, v: f64) -> Result<Option<i64>, E> {
            if v.fract() == 0.0 && v.abs() < EXACT {
                Ok(Some(v as i64))
            } else {
                Err(E::invalid_value(de::Unexpected::Float(v), &self))
            }
        }
    }
    d.deserialize_any(V)
}

/// [`signed_or_null`] as a value of its own, for `next_value::<Seed>()`.
#[derive(Debug)]
pub(crate) struct Seed(pub Option<i64>);

impl<'de> serde::Deserialize<'de> for Seed {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Seed, D::Error> {
        signed_or_null(d).map(Seed)
    }
}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    #[derive(Deserialize, Debug)]
    struct Ids {
        #[serde(deserialize_with = "super::unsigned")]
        t: u64,
        seed: super::Seed,
    }

    /// Whole floats below 2⁵³ read as the integers they are; a fraction, a negative count, a
    /// float beyond 2⁵³ or text is refused saying what was expected.
    #[test]
    fn whole_floats_are_whole_numbers() {
        let read = |s: &str| serde_json::from_str::<Ids>(s).map(|i| (i.t, i.seed.0));
        assert_eq!(read(r#"{"t": 3.0, "seed": 5.0}"#).unwrap(), (3, Some(5)));
        assert_eq!(read(r#"{"t": 3, "seed": -5}"#).unwrap(), (3, Some(-5)));
        assert_eq!(read(r#"{"t": 0, "seed": null}"#).unwrap(), (0, None));
        for bad in [
            r#"{"t": 2.5, "seed": 1}"#,
            r#"{"t": -1, "seed": 1}"#,
            r#"{"t": 1e16, "seed": 1}"#,
            r#"{"t": "3", "seed": 1}"#,
            r#"{"t": 1, "seed": 0.5}"#,
            r#"{"t": 1, "seed": 9223372036854775808}"#,
        ] {
            let e = read(bad).unwrap_err().to_string();
            assert!(e.contains("expected a whole number"), "{bad}: {e}");
        }
    }
}
