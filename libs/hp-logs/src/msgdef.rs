//! ROS message definitions (`.msg` text, ROS 1 and ROS 2 dialects) as the log files carry
//! them: the main definition, then every dependency after a line of `=` and `MSG: pkg/Type`.
//!
//! Type names are normalised to `pkg/Type` (ROS 2's `pkg/msg/Type` loses its `/msg/`);
//! relative names resolve against the package of the definition that uses them, and
//! ROS 1's bare `Header` means `std_msgs/Header`.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::LogError;

/// Which wire format (and primitive set) a definition belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dialect {
    /// ROS 1: `time`/`duration` primitives, `byte` = int8, `char` = uint8, no bounds.
    Ros1,
    /// ROS 2 (`ros2msg`): bounded strings and sequences, `byte` = octet.
    Ros2,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Prim {
    Bool,
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
    String,
    WString,
    /// ROS 1 `time`: u32 sec, u32 nsec.
    Time,
    /// ROS 1 `duration`: i32 sec, i32 nsec.
    Duration,
}

impl Prim {
    fn parse(name: &str, dialect: Dialect) -> Option<Prim> {
        Some(match name {
            "bool" => Prim::Bool,
            "int8" => Prim::I8,
            "uint8" => Prim::U8,
            "byte" => match dialect {
                Dialect::Ros1 => Prim::I8,
                Dialect::Ros2 => Prim::U8,
            },
            "char" => Prim::U8,
            "int16" => Prim::I16,
            "uint16" => Prim::U16,
            "int32" => Prim::I32,
            "uint32" => Prim::U32,
            "int64" => Prim::I64,
            "uint64" => Prim::U64,
            "float32" => Prim::F32,
            "float64" => Prim::F64,
            "string" => Prim::String,
            "wstring" if dialect == Dialect::Ros2 => Prim::WString,
            "time" if dialect == Dialect::Ros1 => Prim::Time,
            "duration" if dialect == Dialect::Ros1 => Prim::Duration,
            _ => return None,
        })
    }

    /// Size in bytes of a fixed-size primitive (strings: `None`).
    pub fn size(self) -> Option<usize> {
        Some(match self {
            Prim::Bool | Prim::I8 | Prim::U8 => 1,
            Prim::I16 | Prim::U16 => 2,
            Prim::I32 | Prim::U32 | Prim::F32 => 4,
            Prim::I64 | Prim::U64 | Prim::F64 | Prim::Time | Prim::Duration => 8,
            Prim::String | Prim::WString => return None,
        })
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BaseType {
    Prim(Prim),
    /// A normalised `pkg/Type` name, resolved in the definition's registry.
    Msg(String),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ArrayKind {
    Scalar,
    /// `T[N]`: no length on the wire.
    Fixed(usize),
    /// `T[]` or `T[<=N]`: a u32 count first.
    Sequence {
        bound: Option<usize>,
    },
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Field {
    pub name: Arc<str>,
    pub base: BaseType,
    pub array: ArrayKind,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Constant {
    pub name: String,
    pub prim: Prim,
    /// The literal as written (strings unquoted).
    pub literal: String,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MsgDef {
    /// `pkg/Type`.
    pub name: String,
    pub fields: Vec<Field>,
    pub constants: Vec<Constant>,
}

/// A main type and every type it refers to, checked to be complete.
/// Looks a type up by its normalised name (the bundled definitions).
pub type Lookup<'a> = &'a dyn Fn(&str) -> Option<MsgDef>;

#[derive(Clone, Debug)]
pub struct Registry {
    pub dialect: Dialect,
    pub root: String,
    pub defs: BTreeMap<String, MsgDef>,
}

/// `pkg/msg/Type` or `pkg/Type` → `pkg/Type`.
pub fn normalise_type_name(name: &str) -> String {
    let name = name.trim();
    let parts: Vec<&str> = name.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg" | "srv" | "action", ty] => format!("{pkg}/{ty}"),
        _ => name.to_string(),
    }
}

/// `pkg/Type` → `pkg/msg/Type` (the form ROS 2 and rosbags print); `pkg/srv/Type_Event`
/// and other full names stay as they are.
pub fn ros2_type_name(name: &str) -> String {
    let n = name.trim();
    match n.split('/').collect::<Vec<_>>().as_slice() {
        [pkg, ty] => format!("{pkg}/msg/{ty}"),
        _ => n.to_string(),
    }
}

fn package_of(name: &str) -> &str {
    name.split_once('/').map(|(p, _)| p).unwrap_or("")
}

fn bad(ty: &str, line: usize, why: impl Into<String>) -> LogError {
    LogError::Schema {
        msgtype: ty.to_string(),
        reason: format!("definition line {line}: {}", why.into()),
    }
}

fn parse_type(
    token: &str,
    pkg: &str,
    dialect: Dialect,
    ty: &str,
    line: usize,
) -> Result<(BaseType, ArrayKind), LogError> {
    let (base, array) = match token.find('[') {
        None => (token, ArrayKind::Scalar),
        Some(i) => {
            let inner = token[i + 1..]
                .strip_suffix(']')
                .ok_or_else(|| bad(ty, line, format!("unclosed `[` in `{token}`")))?;
            let kind = if inner.is_empty() {
                ArrayKind::Sequence { bound: None }
            } else if let Some(b) = inner.strip_prefix("<=") {
                let n = b
                    .parse()
                    .map_err(|_| bad(ty, line, format!("bad bound in `{token}`")))?;
                ArrayKind::Sequence { bound: Some(n) }
            } else {
                let n = inner
                    .parse()
                    .map_err(|_| bad(ty, line, format!("bad array size in `{token}`")))?;
                ArrayKind::Fixed(n)
            };
            (&token[..i], kind)
        }
    };
    // Bounded strings `string<=N`: the bound only limits what writers may send.
    let base = base.split_once("<=").map(|(b, _)| b).unwrap_or(base);
    if let Some(p) = Prim::parse(base, dialect) {
        return Ok((BaseType::Prim(p), array));
    }
    if base.is_empty()
        || !base
            .chars()
            .all(|c| c.is_alphanumeric() || c == '_' || c == '/')
    {
        return Err(bad(ty, line, format!("bad type `{token}`")));
    }
    let full = if base.contains('/') {
        normalise_type_name(base)
    } else if base == "Header" && dialect == Dialect::Ros1 {
        "std_msgs/Header".to_string()
    } else {
        format!("{pkg}/{base}")
    };
    Ok((BaseType::Msg(full), array))
}

/// Parse the fields and constants of one definition body (no `MSG:` sections).
pub fn parse_body(name: &str, text: &str, dialect: Dialect) -> Result<MsgDef, LogError> {
    let pkg = package_of(name);
    let mut def = MsgDef {
        name: name.to_string(),
        fields: Vec::new(),
        constants: Vec::new(),
    };
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (type_tok, rest) = line
            .split_once(char::is_whitespace)
            .ok_or_else(|| bad(name, line_no, format!("expected `TYPE NAME`, got `{line}`")))?;
        let rest = rest.trim_start();
        // A constant: `TYPE NAME=VALUE`. String constants keep `#` as part of the value.
        let name_end = rest
            .find(|c: char| c.is_whitespace() || c == '=')
            .unwrap_or(rest.len());
        let field_name = &rest[..name_end];
        let after = rest[name_end..].trim_start();
        if field_name.is_empty() {
            return Err(bad(
                name,
                line_no,
                format!("field without a name: `{line}`"),
            ));
        }
        if let Some(value) = after.strip_prefix('=') {
            let (base, array) = parse_type(type_tok, pkg, dialect, name, line_no)?;
            let prim = match (base, array) {
                (BaseType::Prim(p), ArrayKind::Scalar) => p,
                _ => {
                    return Err(bad(
                        name,
                        line_no,
                        format!("constant `{field_name}` must have a primitive type"),
                    ));
                }
            };
            let literal = if prim == Prim::String {
                value.trim().to_string()
            } else {
                strip_comment(value).trim().to_string()
            };
            def.constants.push(Constant {
                name: field_name.to_string(),
                prim,
                literal,
            });
            continue;
        }
        // Fields may carry a default value (ROS 2); it does not affect the wire format.
        let (base, array) = parse_type(type_tok, pkg, dialect, name, line_no)?;
        if !field_name.chars().all(|c| c.is_alphanumeric() || c == '_') {
            return Err(bad(name, line_no, format!("bad field name `{field_name}`")));
        }
        def.fields.push(Field {
            name: Arc::from(field_name),
            base,
            array,
        });
    }
    Ok(def)
}

fn strip_comment(s: &str) -> &str {
    s.split_once('#').map(|(a, _)| a).unwrap_or(s)
}

impl Registry {
    /// Parse a full definition text (main type first, then `MSG:` sections) for `root`.
    /// Types it refers to but does not define are taken from `fallback` when given
    /// (the bundled standard definitions); anything still missing is an error.
    pub fn parse(
        root: &str,
        text: &str,
        dialect: Dialect,
        fallback: Option<Lookup<'_>>,
    ) -> Result<Registry, LogError> {
        let root = normalise_type_name(root);
        let mut defs = BTreeMap::new();
        let mut current_name = root.clone();
        let mut body = String::new();
        let mut flush = |name: &str, body: &str| -> Result<(), LogError> {
            // rosbag2 stores a service's `.srv` text (request `---` response) as the
            // definition of its `_Event` topics; the event type itself is implied.
            if let Some(svc) = name.strip_suffix("_Event")
                && body.lines().any(|l| l.trim() == "---")
            {
                let mut parts = body.splitn(2, "\n---");
                let req = parts.next().unwrap_or("");
                let resp = parts.next().unwrap_or("").trim_start_matches('-');
                let (rq, rs) = (format!("{svc}_Request"), format!("{svc}_Response"));
                defs.insert(rq.clone(), parse_body(&rq, req, dialect)?);
                defs.insert(rs.clone(), parse_body(&rs, resp, dialect)?);
                let event = format!(
                    "service_msgs/ServiceEventInfo info\n{rq}[<=1] request\n{rs}[<=1] response\n"
                );
                defs.insert(name.to_string(), parse_body(name, &event, dialect)?);
                return Ok(());
            }
            let def = parse_body(name, body, dialect)?;
            defs.entry(name.to_string()).or_insert(def);
            Ok(())
        };
        for line in text.lines() {
            let t = line.trim();
            if t.len() >= 3 && t.chars().all(|c| c == '=') {
                flush(&current_name, &body)?;
                body.clear();
                current_name = String::new();
                continue;
            }
            if current_name.is_empty() {
                if let Some(n) = t.strip_prefix("MSG:") {
                    current_name = normalise_type_name(n);
                    continue;
                }
                if t.is_empty() {
                    continue;
                }
                return Err(LogError::Schema {
                    msgtype: root.clone(),
                    reason: format!("expected `MSG: pkg/Type` after a separator, got `{t}`"),
                });
            }
            body.push_str(line);
            body.push('\n');
        }
        if !current_name.is_empty() {
            flush(&current_name, &body)?;
        }
        let mut reg = Registry {
            dialect,
            root,
            defs,
        };
        reg.resolve(fallback)?;
        Ok(reg)
    }

    fn resolve(&mut self, fallback: Option<Lookup<'_>>) -> Result<(), LogError> {
        let mut todo = vec![self.root.clone()];
        let mut seen = std::collections::BTreeSet::new();
        while let Some(name) = todo.pop() {
            if !seen.insert(name.clone()) {
                continue;
            }
            if !self.defs.contains_key(&name) {
                match fallback.and_then(|f| f(&name)) {
                    Some(def) => {
                        self.defs.insert(name.clone(), def);
                    }
                    None => {
                        return Err(LogError::Schema {
                            msgtype: self.root.clone(),
                            reason: format!("type `{name}` is used but not defined"),
                        });
                    }
                }
            }
            for f in &self.defs[&name].fields {
                if let BaseType::Msg(m) = &f.base {
                    todo.push(m.clone());
                }
            }
        }
        // Recursive types cannot be decoded from a finite message.
        self.check_acyclic(&self.root.clone(), &mut Vec::new())
    }

    fn check_acyclic(&self, name: &str, stack: &mut Vec<String>) -> Result<(), LogError> {
        if stack.iter().any(|s| s == name) {
            return Err(LogError::Schema {
                msgtype: self.root.clone(),
                reason: format!("type `{name}` contains itself"),
            });
        }
        stack.push(name.to_string());
        for f in &self.defs[name].fields {
            if let BaseType::Msg(m) = &f.base {
                self.check_acyclic(m, stack)?;
            }
        }
        stack.pop();
        Ok(())
    }

    /// A registry built from `lookup` alone (the bundled definitions).
    pub fn from_lookup(
        root: &str,
        dialect: Dialect,
        lookup: Lookup<'_>,
    ) -> Result<Registry, LogError> {
        let mut reg = Registry {
            dialect,
            root: normalise_type_name(root),
            defs: BTreeMap::new(),
        };
        reg.resolve(Some(lookup))?;
        Ok(reg)
    }

    pub fn root_def(&self) -> &MsgDef {
        &self.defs[&self.root]
    }

    pub fn def(&self, name: &str) -> &MsgDef {
        &self.defs[name]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_fields_constants_bounds_and_sections() {
        let text = "# c\nuint8 A=1 # one\nstring S=a # not a comment\nint32[] xs\nfloat64[3] v 1 2 3\nstring<=5[<=2] names\nHeader header\n================\nMSG: std_msgs/msg/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n=====\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
        let reg = Registry::parse("pkg/msg/T", text, Dialect::Ros2, None).unwrap_err();
        // In ROS 2, a bare `Header` is relative to the package: pkg/Header is undefined.
        assert!(reg.to_string().contains("pkg/Header"), "{reg}");
        let text = text.replace("Header header", "std_msgs/Header header");
        let reg = Registry::parse("pkg/msg/T", &text, Dialect::Ros2, None).unwrap();
        let d = reg.root_def();
        assert_eq!(d.name, "pkg/T");
        assert_eq!(d.constants[0].literal, "1");
        assert_eq!(d.constants[1].literal, "a # not a comment");
        assert_eq!(d.fields.len(), 4);
        assert_eq!(d.fields[0].array, ArrayKind::Sequence { bound: None });
        assert_eq!(d.fields[1].array, ArrayKind::Fixed(3));
        assert_eq!(d.fields[2].array, ArrayKind::Sequence { bound: Some(2) });
        assert_eq!(d.fields[2].base, BaseType::Prim(Prim::String));
        assert_eq!(reg.defs.len(), 3);
    }

    #[test]
    fn ros1_header_and_time() {
        let text = "Header header\ntime t\n====\nMSG: std_msgs/Header\nuint32 seq\ntime stamp\nstring frame_id\n";
        let reg = Registry::parse("a/B", text, Dialect::Ros1, None).unwrap();
        assert_eq!(
            reg.root_def().fields[0].base,
            BaseType::Msg("std_msgs/Header".into())
        );
        assert_eq!(reg.root_def().fields[1].base, BaseType::Prim(Prim::Time));
    }

    #[test]
    fn errors_name_the_line() {
        let e = Registry::parse("a/B", "int32 x\nfoo[ y\n", Dialect::Ros2, None).unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
        let e = Registry::parse("a/B", "a/B self\n", Dialect::Ros2, None).unwrap_err();
        assert!(e.to_string().contains("contains itself"), "{e}");
    }
}
