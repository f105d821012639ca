//! Serde helpers for values that come from outside and may be non-finite.
//!
//! JSON has no NaN or infinity (serde_json writes them as `null` and cannot read them back), yet a
//! recording must hold exactly what the site received — a hostile remote may send NaN, and a faulty
//! sensor may report it — so that a replay gives the same decision. These helpers write non-finite
//! values as the strings `"NaN"`, `"inf"` and `"-inf"` and read them back bit-exactly (NaN
//! payloads aside, which no decision depends on).

use serde::{Deserialize, Deserializer, Serialize, Serializer};

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum Repr {
    Number(f64),
    Text(String),
}

fn to_repr(v: f64) -> Repr {
    if v.is_finite() {
        Repr::Number(v)
    } else if v.is_nan() {
        Repr::Text("NaN".into())
    } else if v > 0.0 {
        Repr::Text("inf".into())
    } else {
        Repr::Text("-inf".into())
    }
}

fn from_repr<E: serde::de::Error>(r: Repr) -> Result<f64, E> {
    match r {
        Repr::Number(v) => Ok(v),
        Repr::Text(t) => match t.as_str() {
            "NaN" => Ok(f64::NAN),
            "inf" => Ok(f64::INFINITY),
            "-inf" => Ok(f64::NEG_INFINITY),
            other => Err(E::custom(format!("not a number: {other:?}"))),
        },
    }
}

/// One `f64`.
pub mod float {
    use super::*;

    /// Serialize.
    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        to_repr(*v).serialize(s)
    }

    /// Deserialize.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        from_repr(Repr::deserialize(d)?)
    }
}

/// A fixed-size array of `f64`.
pub mod float_array {
    use super::*;

    /// Serialize.
    pub fn serialize<S: Serializer, const N: usize>(v: &[f64; N], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(v.iter().map(|x| to_repr(*x)))
    }

    /// Deserialize.
    pub fn deserialize<'de, D: Deserializer<'de>, const N: usize>(
        d: D,
    ) -> Result<[f64; N], D::Error> {
        let v = Vec::<Repr>::deserialize(d)?;
        if v.len() != N {
            return Err(serde::de::Error::invalid_length(
                v.len(),
                &"the fixed array length",
            ));
        }
        let mut out = [0.0; N];
        for (o, r) in out.iter_mut().zip(v) {
            *o = from_repr(r)?;
        }
        Ok(out)
    }
}

/// An optional joint vector.
pub mod joints_opt {
    use super::*;
    use crate::kinematics::{JointVector, DOF};

    /// Serialize.
    pub fn serialize<S: Serializer>(v: &Option<JointVector>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            None => s.serialize_none(),
            Some(q) => s.collect_seq(q.iter().map(|x| to_repr(*x))),
        }
    }

    /// Deserialize.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<JointVector>, D::Error> {
        let Some(v) = Option::<Vec<Repr>>::deserialize(d)? else {
            return Ok(None);
        };
        if v.len() != DOF {
            return Err(serde::de::Error::invalid_length(v.len(), &"7 joints"));
        }
        let mut q = JointVector::zeros();
        for (i, r) in v.into_iter().enumerate() {
            q[i] = from_repr(r)?;
        }
        Ok(Some(q))
    }
}
