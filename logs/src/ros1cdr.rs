//! ROS 1 → ROS 2 message conversion for copying a bag's topics into a ROS 2 MCAP: parses a
//! connection's `message_definition` (the main type plus its `MSG: pkg/Type` dependencies),
//! transcodes each message from ROS 1 serialisation to CDR (XCDR1, little endian) and writes
//! the ROS 2 `.msg` schema text (`ros2msg`) so Foxglove and rosbags decode the result.
//!
//! The mapping is `rosbags`' (`rosbags-convert`): `std_msgs/Header` loses its `seq`, `time` and
//! `duration` become `builtin_interfaces/Time` / `Duration` (the same two 32-bit words), an
//! empty message gets ROS 2's one-byte `structure_needs_at_least_one_member`. Every length is
//! checked against the bytes left, so a garbled message is an error string, never a panic.

use std::collections::HashMap;

/// Nesting depth accepted in definitions (real messages stay below 10).
const MAX_DEPTH: usize = 32;

/// A field's base type.
#[derive(Clone, Debug, PartialEq, Eq)]
enum Base {
    /// Fixed-size primitive of `size` bytes (bool, ints, floats, byte, char).
    Prim { name: &'static str, size: usize },
    /// `string`.
    Str,
    /// `time` (ROS 2: `builtin_interfaces/Time`).
    Time,
    /// `duration` (ROS 2: `builtin_interfaces/Duration`).
    Duration,
    /// A message type, by full name `pkg/Type`.
    Msg(String),
}

#[derive(Clone, Debug, PartialEq, Eq)]
enum Arity {
    One,
    /// `T[]`.
    Seq,
    /// `T[N]`.
    Fixed(usize),
}

#[derive(Clone, Debug, PartialEq, Eq)]
struct Field {
    base: Base,
    arity: Arity,
    name: String,
    /// Bounded `T[<=N]` (ROS 2 only; kept for the schema text).
    bound: Option<String>,
}

#[derive(Clone, Debug, Default)]
struct MsgDef {
    fields: Vec<Field>,
    /// Constant lines, as written (`uint8 FOO=1`).
    constants: Vec<String>,
}

/// A parsed ROS 1 message definition: converts messages of its type to CDR.
#[derive(Clone, Debug)]
pub struct Ros1Type {
    /// Full name, `pkg/Type`.
    name: String,
    defs: HashMap<String, MsgDef>,
}

fn prim(name: &str) -> Option<Base> {
    let (n, size): (&'static str, usize) = match name {
        "bool" => ("bool", 1),
        "int8" => ("int8", 1),
        "uint8" => ("uint8", 1),
        "byte" => ("byte", 1),
        "char" => ("char", 1),
        "int16" => ("int16", 2),
        "uint16" => ("uint16", 2),
        "int32" => ("int32", 4),
        "uint32" => ("uint32", 4),
        "int64" => ("int64", 8),
        "uint64" => ("uint64", 8),
        "float32" => ("float32", 4),
        "float64" => ("float64", 8),
        "string" => return Some(Base::Str),
        "time" => return Some(Base::Time),
        "duration" => return Some(Base::Duration),
        _ => return None,
    };
    Some(Base::Prim { name: n, size })
}

/// `pkg/msg/Type` → `pkg/Type`.
fn ros1_name(name: &str) -> String {
    crate::msgs::normalize_type(name)
}

/// `pkg/Type` → `pkg/msg/Type` (the ROS 2 schema name).
pub fn ros2_name(name: &str) -> String {
    let n = ros1_name(name);
    match n.split_once('/') {
        Some((p, t)) if !t.contains('/') => format!("{p}/msg/{t}"),
        _ => n,
    }
}

fn parse_field(line: &str, pkg: &str) -> Result<Option<Field>, String> {
    let mut it = line.split_whitespace();
    let (Some(ty), Some(rest)) = (it.next(), it.next()) else {
        return Err(format!("definition line {line:?} is not `TYPE NAME`"));
    };
    if rest.contains('=') || it.clone().next().is_some_and(|t| t.starts_with('=')) {
        return Ok(None);
    }
    let (base_name, arity, bound) = match ty.find('[') {
        Some(i) => {
            let inner = ty[i + 1..]
                .strip_suffix(']')
                .ok_or_else(|| format!("array type {ty:?} lacks its closing ]"))?;
            let arity = if inner.is_empty() {
                (Arity::Seq, None)
            } else if let Some(b) = inner.strip_prefix("<=") {
                (Arity::Seq, Some(b.to_string()))
            } else {
                let n: usize = inner
                    .parse()
                    .map_err(|_| format!("array size in {ty:?} is not a number"))?;
                (Arity::Fixed(n), None)
            };
            (&ty[..i], arity.0, arity.1)
        }
        None => (ty, Arity::One, None),
    };
    // `string<=N` bounded strings (ROS 2 syntax) read as strings.
    let base_name = base_name.split("<=").next().unwrap_or(base_name);
    let base = match prim(base_name) {
        Some(b) => b,
        None if base_name == "Header" => Base::Msg("std_msgs/Header".into()),
        None if base_name.contains('/') => Base::Msg(ros1_name(base_name)),
        None => Base::Msg(format!("{pkg}/{base_name}")),
    };
    Ok(Some(Field {
        base,
        arity,
        name: rest.to_string(),
        bound,
    }))
}

fn strip_comment(line: &str) -> &str {
    // A string constant's value runs to the end of the line (it may hold '#').
    let t = line.trim_start();
    if t.starts_with("string ") {
        if let Some(eq) = t.find('=') {
            if t.find('#').is_none_or(|h| h > eq) {
                return line.trim();
            }
        }
    }
    match line.find('#') {
        Some(i) => line[..i].trim(),
        None => line.trim(),
    }
}

impl Ros1Type {
    /// Parses the `message_definition` of a connection of type `name` (`pkg/Type`).
    pub fn parse(name: &str, definition: &str) -> Result<Ros1Type, String> {
        let name = ros1_name(name);
        let main_pkg = name.split('/').next().unwrap_or("").to_string();
        let mut defs: HashMap<String, MsgDef> = HashMap::new();
        let mut current = name.clone();
        let mut pkg = main_pkg;
        let mut def = MsgDef::default();
        for raw in definition.lines() {
            if raw.starts_with("==") && raw.trim().chars().all(|c| c == '=') {
                defs.insert(std::mem::take(&mut current), std::mem::take(&mut def));
                continue;
            }
            let line = strip_comment(raw);
            if line.is_empty() {
                continue;
            }
            if let Some(t) = line.strip_prefix("MSG:") {
                current = ros1_name(t.trim());
                pkg = current.split('/').next().unwrap_or("").to_string();
                continue;
            }
            match parse_field(line, &pkg)? {
                Some(f) => def.fields.push(f),
                None => def
                    .constants
                    .push(line.split_whitespace().collect::<Vec<_>>().join(" ")),
            }
        }
        defs.insert(current, def);
        defs.remove("");
        // Every referenced type must be defined.
        for d in defs.values() {
            for f in &d.fields {
                if let Base::Msg(t) = &f.base {
                    if !defs.contains_key(t) && t != "std_msgs/Header" {
                        return Err(format!(
                            "definition of {name} uses {t}, which it does not define"
                        ));
                    }
                }
            }
        }
        if !defs.contains_key(&name) {
            return Err(format!("definition of {name} is empty"));
        }
        let t = Ros1Type { name, defs };
        t.check_depth(&t.name, 0)?;
        Ok(t)
    }

    fn check_depth(&self, ty: &str, depth: usize) -> Result<(), String> {
        if depth > MAX_DEPTH {
            return Err(format!(
                "{} nests types deeper than {MAX_DEPTH} (recursive definition?)",
                self.name
            ));
        }
        if let Some(d) = self.defs.get(ty) {
            for f in &d.fields {
                if let Base::Msg(t) = &f.base {
                    self.check_depth(t, depth + 1)?;
                }
            }
        }
        Ok(())
    }

    /// The ROS 2 schema name, `pkg/msg/Type`.
    pub fn ros2_name(&self) -> String {
        ros2_name(&self.name)
    }

    /// Transcodes one ROS 1 message to CDR (with its 4-byte little-endian encapsulation header).
    pub fn to_cdr(&self, ros1: &[u8]) -> Result<Vec<u8>, String> {
        let mut t = Transcoder {
            src: ros1,
            pos: 0,
            out: Vec::with_capacity(ros1.len() + 64),
        };
        t.out.extend_from_slice(&[0, 1, 0, 0]);
        t.message(self, &self.name)?;
        if t.pos != ros1.len() {
            return Err(format!(
                "{}: message has {} bytes, its definition reads {}",
                self.name,
                ros1.len(),
                t.pos
            ));
        }
        Ok(t.out)
    }

    /// The ROS 2 `.msg` schema text (`ros2msg` encoding): the main type's fields, then each
    /// dependency after a `===` line as `MSG: pkg/Type` (the layout rosbag2 and rosbags write).
    pub fn ros2_schema(&self) -> String {
        let mut order: Vec<String> = Vec::new();
        self.collect_deps(&self.name, &mut order);
        let mut out = self.ros2_fields(&self.name);
        for dep in order.iter().filter(|d| **d != self.name) {
            out.push_str(&"=".repeat(80));
            out.push('\n');
            out.push_str(&format!("MSG: {dep}\n"));
            out.push_str(&self.ros2_fields(dep));
        }
        out
    }

    fn collect_deps(&self, ty: &str, order: &mut Vec<String>) {
        let fields: Vec<Field> = match ty {
            "std_msgs/Header" => vec![Field {
                base: Base::Time,
                arity: Arity::One,
                name: "stamp".into(),
                bound: None,
            }],
            "builtin_interfaces/Time" | "builtin_interfaces/Duration" => Vec::new(),
            _ => self
                .defs
                .get(ty)
                .map(|d| d.fields.clone())
                .unwrap_or_default(),
        };
        for f in fields {
            let dep = match &f.base {
                Base::Msg(t) => t.clone(),
                Base::Time => "builtin_interfaces/Time".into(),
                Base::Duration => "builtin_interfaces/Duration".into(),
                _ => continue,
            };
            if !order.contains(&dep) {
                order.push(dep.clone());
                self.collect_deps(&dep, order);
            }
        }
    }

    fn ros2_fields(&self, ty: &str) -> String {
        match ty {
            "std_msgs/Header" => return "builtin_interfaces/Time stamp\nstring frame_id\n".into(),
            "builtin_interfaces/Time" => return "int32 sec\nuint32 nanosec\n".into(),
            "builtin_interfaces/Duration" => return "int32 sec\nuint32 nanosec\n".into(),
            _ => {}
        }
        let Some(d) = self.defs.get(ty) else {
            return String::new();
        };
        let mut out = String::new();
        for c in &d.constants {
            out.push_str(c);
            out.push('\n');
        }
        for f in &d.fields {
            let base = match &f.base {
                Base::Prim { name, .. } => name.to_string(),
                Base::Str => "string".into(),
                Base::Time => "builtin_interfaces/Time".into(),
                Base::Duration => "builtin_interfaces/Duration".into(),
                Base::Msg(t) => t.clone(),
            };
            let suffix = match (&f.arity, &f.bound) {
                (Arity::One, _) => String::new(),
                (Arity::Seq, Some(b)) => format!("[<={b}]"),
                (Arity::Seq, None) => "[]".into(),
                (Arity::Fixed(n), _) => format!("[{n}]"),
            };
            out.push_str(&format!("{base}{suffix} {}\n", f.name));
        }
        out
    }
}

struct Transcoder<'a> {
    src: &'a [u8],
    pos: usize,
    out: Vec<u8>,
}

impl<'a> Transcoder<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.src.len())
            .ok_or_else(|| {
                format!(
                    "message ends early: need {n} bytes at offset {}, {} left",
                    self.pos,
                    self.src.len() - self.pos
                )
            })?;
        let s = &self.src[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    /// Pads the output to `n` (relative to the CDR payload after the 4-byte header).
    fn align(&mut self, n: usize) {
        let rel = self.out.len() - 4;
        let pad = (n - rel % n) % n;
        self.out.extend(std::iter::repeat_n(0u8, pad));
    }

    fn u32(&mut self) -> Result<u32, String> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }

    fn copy(&mut self, n: usize) -> Result<(), String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.src.len())
            .ok_or_else(|| {
                format!(
                    "message ends early: need {n} bytes at offset {}, {} left",
                    self.pos,
                    self.src.len() - self.pos
                )
            })?;
        self.out.extend_from_slice(&self.src[self.pos..end]);
        self.pos = end;
        Ok(())
    }

    /// Element count of a sequence, checked against the bytes left (each element is at least
    /// `min` bytes in ROS 1; at least one byte is assumed, so empty structs cannot blow up).
    fn count(&mut self, min: usize) -> Result<usize, String> {
        let n = self.u32()? as usize;
        let left = self.src.len() - self.pos;
        if n.saturating_mul(min.max(1)) > left {
            return Err(format!(
                "sequence of {n} elements at offset {} exceeds the {left} bytes left",
                self.pos - 4
            ));
        }
        Ok(n)
    }

    fn message(&mut self, ty: &Ros1Type, name: &str) -> Result<(), String> {
        if name == "std_msgs/Header" {
            // ROS 1 `uint32 seq, time stamp, string frame_id`: seq is dropped (the ROS 2 Header).
            self.take(4)?;
            self.time()?;
            return self.string();
        }
        let Some(def) = ty.defs.get(name) else {
            return Err(format!("type {name} not defined"));
        };
        if def.fields.is_empty() {
            // ROS 2: `uint8 structure_needs_at_least_one_member`.
            self.out.push(0);
            return Ok(());
        }
        for f in &def.fields {
            match f.arity {
                Arity::One => self.value(ty, &f.base)?,
                Arity::Fixed(n) => self.values(ty, &f.base, n)?,
                Arity::Seq => {
                    let n = self.count(min_size(ty, &f.base, 0))?;
                    self.align(4);
                    self.out.extend_from_slice(&(n as u32).to_le_bytes());
                    self.values(ty, &f.base, n)?;
                }
            }
        }
        Ok(())
    }

    fn time(&mut self) -> Result<(), String> {
        self.align(4);
        self.copy(8)
    }

    fn string(&mut self) -> Result<(), String> {
        let n = self.u32()? as usize;
        let s = self.take(n)?;
        self.align(4);
        self.out
            .extend_from_slice(&((n as u32).saturating_add(1)).to_le_bytes());
        self.out.extend_from_slice(s);
        self.out.push(0);
        Ok(())
    }

    fn value(&mut self, ty: &Ros1Type, base: &Base) -> Result<(), String> {
        match base {
            Base::Prim { size, .. } => {
                self.align(*size);
                self.copy(*size)
            }
            Base::Str => self.string(),
            Base::Time | Base::Duration => self.time(),
            Base::Msg(m) => self.message(ty, m),
        }
    }

    fn values(&mut self, ty: &Ros1Type, base: &Base, n: usize) -> Result<(), String> {
        match base {
            // Contiguous primitives: one alignment, one copy.
            Base::Prim { size, .. } => {
                if n > 0 {
                    self.align(*size);
                    let bytes = n
                        .checked_mul(*size)
                        .ok_or_else(|| format!("array of {n} elements overflows"))?;
                    self.copy(bytes)?;
                }
                Ok(())
            }
            _ => {
                for _ in 0..n {
                    self.value(ty, base)?;
                }
                Ok(())
            }
        }
    }
}

/// Smallest ROS 1 size of one value of `base` (for bounding sequence counts).
fn min_size(ty: &Ros1Type, base: &Base, depth: usize) -> usize {
    if depth > MAX_DEPTH {
        return 0;
    }
    match base {
        Base::Prim { size, .. } => *size,
        Base::Str => 4,
        Base::Time | Base::Duration => 8,
        Base::Msg(m) => ty.defs.get(m).map_or(0, |d| {
            d.fields
                .iter()
                .map(|f| match f.arity {
                    Arity::One => min_size(ty, &f.base, depth + 1),
                    Arity::Seq => 4,
                    Arity::Fixed(n) => n.saturating_mul(min_size(ty, &f.base, depth + 1)),
                })
                .fold(0usize, |a, b| a.saturating_add(b))
        }),
    }
}
