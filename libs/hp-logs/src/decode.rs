//! Schema-driven decoding of message bytes: ROS 2 CDR (XCDR1, as rmw writes it, both
//! byte orders) and the ROS 1 wire format. Nothing is guessed: every byte is read as the
//! definition in the file says, and leftover bytes mean the definition does not match.

use std::sync::Arc;

use crate::LogError;
use crate::msgdef::{ArrayKind, BaseType, Dialect, Field, Prim, Registry};
use crate::value::Value;

/// Decode one message of `reg.root` from `data` (for CDR: including the 4-byte
/// encapsulation header).
pub fn decode(reg: &Registry, data: &[u8]) -> Result<Value, LogError> {
    let mut r = match reg.dialect {
        Dialect::Ros2 => {
            if data.len() < 4 {
                return Err(err(reg, 0, "shorter than the 4-byte CDR header"));
            }
            let le = match data[1] {
                0 => false,
                1 => true,
                k => {
                    return Err(err(
                        reg,
                        1,
                        format!("encapsulation kind {k} is not plain CDR (0 = BE, 1 = LE)"),
                    ));
                }
            };
            Reader {
                data: &data[4..],
                pos: 0,
                le,
                cdr: true,
            }
        }
        Dialect::Ros1 => Reader {
            data,
            pos: 0,
            le: true,
            cdr: false,
        },
    };
    let root = reg.root.clone();
    let v = r
        .read_struct(reg, &root)
        .map_err(|(pos, why)| err(reg, pos, why))?;
    let left = r.data.len() - r.pos;
    // CDR writers may pad the end to a 4- or 8-byte boundary; more is a mismatch.
    let allowed = if r.cdr { 7 } else { 0 };
    if left > allowed {
        return Err(err(
            reg,
            r.pos,
            format!(
                "{left} bytes left after the last field: the definition does not match the data"
            ),
        ));
    }
    Ok(v)
}

fn err(reg: &Registry, pos: usize, why: impl Into<String>) -> LogError {
    LogError::Decode {
        msgtype: reg.root.clone(),
        reason: format!("at byte {pos}: {}", why.into()),
    }
}

type R<T> = Result<T, (usize, String)>;

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    le: bool,
    cdr: bool,
}

macro_rules! read_num {
    ($self:ident, $t:ty) => {{
        let n = std::mem::size_of::<$t>();
        $self.align(n)?;
        let b = $self.take(n)?;
        let arr: [u8; std::mem::size_of::<$t>()] = b.try_into().expect("length checked");
        if $self.le {
            <$t>::from_le_bytes(arr)
        } else {
            <$t>::from_be_bytes(arr)
        }
    }};
}

impl<'a> Reader<'a> {
    fn align(&mut self, n: usize) -> R<()> {
        if self.cdr && n > 1 {
            let pad = (n - self.pos % n) % n;
            self.take(pad)?;
        }
        Ok(())
    }

    fn take(&mut self, n: usize) -> R<&'a [u8]> {
        if self.data.len() - self.pos < n {
            return Err((
                self.pos,
                format!("needs {n} more bytes, {} left", self.data.len() - self.pos),
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u32(&mut self) -> R<u32> {
        Ok(read_num!(self, u32))
    }

    /// A count, checked against the bytes that are left so garbage cannot allocate.
    fn count(&mut self, min_elem: usize) -> R<usize> {
        let at = self.pos;
        let n = self.u32()? as usize;
        let left = self.data.len() - self.pos;
        if n.saturating_mul(min_elem.max(1)) > left {
            return Err((at, format!("length {n} exceeds the {left} bytes left")));
        }
        Ok(n)
    }

    fn string(&mut self) -> R<String> {
        let at = self.pos;
        let n = self.count(1)?;
        let mut b = self.take(n)?;
        if self.cdr {
            // CDR strings count and carry their NUL terminator.
            if let Some((&0, rest)) = b.split_last() {
                b = rest;
            }
        }
        String::from_utf8(b.to_vec()).map_err(|_| (at, "string is not UTF-8".to_string()))
    }

    fn prim(&mut self, p: Prim) -> R<Value> {
        Ok(match p {
            Prim::Bool => {
                let b = self.take(1)?[0];
                Value::Bool(b != 0)
            }
            Prim::I8 => Value::Int(self.take(1)?[0] as i8 as i64),
            Prim::U8 => Value::UInt(self.take(1)?[0] as u64),
            Prim::I16 => Value::Int(read_num!(self, i16) as i64),
            Prim::U16 => Value::UInt(read_num!(self, u16) as u64),
            Prim::I32 => Value::Int(read_num!(self, i32) as i64),
            Prim::U32 => Value::UInt(read_num!(self, u32) as u64),
            Prim::I64 => Value::Int(read_num!(self, i64)),
            Prim::U64 => Value::UInt(read_num!(self, u64)),
            Prim::F32 => Value::Float(read_num!(self, f32) as f64),
            Prim::F64 => Value::Float(read_num!(self, f64)),
            Prim::String => Value::Str(self.string()?),
            Prim::WString => return Err((self.pos, "wstring is not supported".into())),
            Prim::Time => {
                let sec = read_num!(self, u32);
                let ns = read_num!(self, u32);
                time_value(Value::UInt(sec as u64), ns as u64)
            }
            Prim::Duration => {
                let sec = read_num!(self, i32);
                let ns = read_num!(self, i32);
                Value::Struct(vec![
                    (Arc::from("sec"), Value::Int(sec as i64)),
                    (Arc::from("nanosec"), Value::Int(ns as i64)),
                ])
            }
        })
    }

    fn read_struct(&mut self, reg: &Registry, name: &str) -> R<Value> {
        let def = reg.def(name);
        if def.fields.is_empty() && self.cdr {
            // rosidl gives empty types one `uint8 structure_needs_at_least_one_member`.
            let b = self.take(1)?[0];
            return Ok(Value::Struct(vec![(
                Arc::from("structure_needs_at_least_one_member"),
                Value::UInt(b as u64),
            )]));
        }
        let mut out = Vec::with_capacity(def.fields.len());
        for f in &def.fields {
            let v = self.read_field(reg, f)?;
            out.push((f.name.clone(), v));
        }
        Ok(Value::Struct(out))
    }

    fn read_one(&mut self, reg: &Registry, base: &BaseType) -> R<Value> {
        match base {
            BaseType::Prim(p) => self.prim(*p),
            BaseType::Msg(m) => self.read_struct(reg, m),
        }
    }

    fn read_field(&mut self, reg: &Registry, f: &Field) -> R<Value> {
        let n = match f.array {
            ArrayKind::Scalar => return self.read_one(reg, &f.base),
            ArrayKind::Fixed(n) => n,
            ArrayKind::Sequence { .. } => {
                let min = match &f.base {
                    BaseType::Prim(p) => p.size().unwrap_or(4),
                    BaseType::Msg(_) => 0,
                };
                self.count(min)?
            }
        };
        // Byte-sized unsigned arrays stay bytes (images, masks).
        if let BaseType::Prim(Prim::U8) = f.base {
            return Ok(Value::Bytes(self.take(n)?.to_vec()));
        }
        if let BaseType::Prim(p) = f.base
            && let Some(sz) = p.size()
            && n.saturating_mul(sz) > self.data.len() - self.pos
        {
            return Err((
                self.pos,
                format!("`{}`: {n} elements exceed the bytes left", f.name),
            ));
        }
        let mut xs = Vec::with_capacity(n.min(1 << 16));
        for _ in 0..n {
            xs.push(self.read_one(reg, &f.base)?);
        }
        Ok(Value::Array(xs))
    }
}

fn time_value(sec: Value, nanosec: u64) -> Value {
    Value::Struct(vec![
        (Arc::from("sec"), sec),
        (Arc::from("nanosec"), Value::UInt(nanosec)),
    ])
}

/// The value of a constant as JSON, typed by its primitive (for summaries and tests).
pub fn constant_json(c: &crate::msgdef::Constant) -> serde_json::Value {
    use serde_json::Value as J;
    let lit = c.literal.trim();
    match c.prim {
        Prim::Bool => J::Bool(matches!(lit, "true" | "True" | "1")),
        Prim::F32 | Prim::F64 => lit
            .parse::<f64>()
            .ok()
            .and_then(serde_json::Number::from_f64)
            .map_or(J::Null, J::Number),
        Prim::String | Prim::WString => J::String(lit.trim_matches(['"', '\'']).to_string()),
        Prim::U8 | Prim::U16 | Prim::U32 | Prim::U64 => lit.parse::<u64>().map_or(J::Null, J::from),
        _ => lit.parse::<i64>().map_or(J::Null, J::from),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reg(text: &str, d: Dialect) -> Registry {
        Registry::parse("t/T", text, d, None).unwrap()
    }

    #[test]
    fn cdr_alignment_is_relative_to_the_body() {
        // uint8 then float64: 7 bytes of padding after the byte (body offset 1 → 8).
        let r = reg("uint8 a\nfloat64 b\nstring s\nint16[] xs\n", Dialect::Ros2);
        let mut d = vec![0, 1, 0, 0, 7];
        d.extend([0; 7]);
        d.extend(2.5f64.to_le_bytes());
        d.extend(3u32.to_le_bytes());
        d.extend(b"hi\0");
        d.push(0); // align the u32 count to 4
        d.extend(2u32.to_le_bytes());
        d.extend(5i16.to_le_bytes());
        d.extend((-6i16).to_le_bytes());
        let v = decode(&r, &d).unwrap();
        assert_eq!(v.field("a"), Some(&Value::UInt(7)));
        assert_eq!(v.field("b"), Some(&Value::Float(2.5)));
        assert_eq!(v.field("s"), Some(&Value::Str("hi".into())));
        assert_eq!(v.field("xs").unwrap().to_f64_vec(), Some(vec![5.0, -6.0]));
    }

    #[test]
    fn big_endian_cdr() {
        let r = reg("int32 a\n", Dialect::Ros2);
        let mut d = vec![0, 0, 0, 0];
        d.extend((-2i32).to_be_bytes());
        assert_eq!(decode(&r, &d).unwrap().field("a"), Some(&Value::Int(-2)));
    }

    #[test]
    fn garbage_is_an_error_not_an_allocation() {
        let r = reg("float64[] xs\n", Dialect::Ros2);
        let mut d = vec![0, 1, 0, 0];
        d.extend(u32::MAX.to_le_bytes());
        let e = decode(&r, &d).unwrap_err().to_string();
        assert!(e.contains("exceeds"), "{e}");
        let r = reg("int32 a\n", Dialect::Ros1);
        let e = decode(&r, &[1, 2, 3, 4, 5]).unwrap_err().to_string();
        assert!(e.contains("1 bytes left"), "{e}");
    }

    #[test]
    fn ros1_has_no_alignment_and_time_is_sec_nanosec() {
        let r = reg("uint8 a\nfloat64 b\ntime t\n", Dialect::Ros1);
        let mut d = vec![9];
        d.extend(1.5f64.to_le_bytes());
        d.extend(3u32.to_le_bytes());
        d.extend(4u32.to_le_bytes());
        let v = decode(&r, &d).unwrap();
        assert_eq!(v.field("b"), Some(&Value::Float(1.5)));
        assert_eq!(v.path("t").unwrap().as_time_ns(), Some(3_000_000_004));
    }
}
