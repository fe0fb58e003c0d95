//! A decoded message: a tree of named fields, typed as the definition says.

use std::sync::Arc;

#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Bool(bool),
    Int(i64),
    UInt(u64),
    Float(f64),
    Str(String),
    /// `uint8[]` / `char[]` (and ROS 2 `byte[]`): kept as bytes, never one value per byte.
    Bytes(Vec<u8>),
    Array(Vec<Value>),
    Struct(Vec<(Arc<str>, Value)>),
}

impl Value {
    /// A field of a struct by name.
    pub fn field(&self, name: &str) -> Option<&Value> {
        match self {
            Value::Struct(fields) => fields.iter().find(|(n, _)| &**n == name).map(|(_, v)| v),
            _ => None,
        }
    }

    /// A nested field by a dotted path (`header.stamp.sec`).
    pub fn path(&self, path: &str) -> Option<&Value> {
        path.split('.').try_fold(self, |v, p| v.field(p))
    }

    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Float(f) => Some(f),
            Value::Int(i) => Some(i as f64),
            Value::UInt(u) => Some(u as f64),
            _ => None,
        }
    }

    pub fn as_i64(&self) -> Option<i64> {
        match *self {
            Value::Int(i) => Some(i),
            Value::UInt(u) => i64::try_from(u).ok(),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    pub fn as_bytes(&self) -> Option<&[u8]> {
        match self {
            Value::Bytes(b) => Some(b),
            _ => None,
        }
    }

    /// A numeric array as f64 (`float64[]`, `float32[]`, integer arrays).
    pub fn to_f64_vec(&self) -> Option<Vec<f64>> {
        match self {
            Value::Array(xs) => xs.iter().map(Value::as_f64).collect(),
            Value::Bytes(b) => Some(b.iter().map(|&x| x as f64).collect()),
            _ => None,
        }
    }

    pub fn to_string_vec(&self) -> Option<Vec<String>> {
        match self {
            Value::Array(xs) => xs.iter().map(|x| x.as_str().map(str::to_string)).collect(),
            _ => None,
        }
    }

    /// `{sec, nanosec}` (ROS 2 `builtin_interfaces/Time`, ROS 1 `time`) as nanoseconds.
    pub fn as_time_ns(&self) -> Option<i64> {
        let sec = self.field("sec")?.as_i64()?;
        let ns = self.field("nanosec")?.as_i64()?;
        sec.checked_mul(1_000_000_000)?.checked_add(ns)
    }

    /// JSON in the shape rosbags' dataclasses print: structs as objects, byte arrays as
    /// lists of numbers, non-finite floats as null.
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::Value as J;
        match self {
            Value::Bool(b) => J::Bool(*b),
            Value::Int(i) => J::from(*i),
            Value::UInt(u) => J::from(*u),
            Value::Float(f) => serde_json::Number::from_f64(*f).map_or(J::Null, J::Number),
            Value::Str(s) => J::String(s.clone()),
            Value::Bytes(b) => J::Array(b.iter().map(|&x| J::from(x)).collect()),
            Value::Array(xs) => J::Array(xs.iter().map(Value::to_json).collect()),
            Value::Struct(fields) => J::Object(
                fields
                    .iter()
                    .map(|(n, v)| (n.to_string(), v.to_json()))
                    .collect(),
            ),
        }
    }
}
