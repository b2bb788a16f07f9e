//! ROS name resolution (`/abs`, `rel` → `/<ns>/rel`, `~/priv` → `/<ns>/<node>/priv`) and
//! remapping rules `from:=to` (`--remap`, as `ros2 run … --ros-args -r from:=to`), matched on
//! the resolved names; `__ns:=/ns` sets the namespace.

use anyhow::{bail, Result};

/// One `from:=to` rule.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Remap {
    /// Name to replace (resolved when applied).
    pub from: String,
    /// Its replacement.
    pub to: String,
}

/// Parses `from:=to`.
pub fn parse_remap(s: &str) -> Result<Remap> {
    match s.split_once(":=") {
        Some((f, t)) if !f.trim().is_empty() && !t.trim().is_empty() => Ok(Remap { from: f.trim().into(), to: t.trim().into() }),
        _ => bail!("remapping '{s}' is not FROM:=TO (e.g. /camera/image_raw:=/cam/color/image)"),
    }
}

/// A normalised namespace: `/` or `/a/b`.
pub fn normalise_namespace(ns: &str) -> String {
    let t = ns.trim().trim_matches('/');
    if t.is_empty() { "/".into() } else { format!("/{t}") }
}

/// Resolves `name` for node `node` in namespace `ns`.
pub fn resolve(name: &str, ns: &str, node: &str) -> String {
    let ns = normalise_namespace(ns);
    let base = if ns == "/" { String::new() } else { ns };
    let name = name.trim();
    if name.starts_with('/') {
        name.trim_end_matches('/').to_string()
    } else if let Some(rest) = name.strip_prefix('~') {
        format!("{base}/{node}/{}", rest.trim_start_matches('/'))
    } else {
        format!("{base}/{name}")
    }
}

/// Resolved, remapped names for one node.
#[derive(Debug, Clone)]
pub struct Resolver {
    /// Namespace (after `__ns:=`).
    pub namespace: String,
    /// Node name.
    pub node: String,
    rules: Vec<Remap>,
}

impl Resolver {
    /// A resolver; `__ns:=` rules set the namespace, the others are name rules.
    pub fn new(namespace: &str, node: &str, remaps: &[Remap]) -> Self {
        let mut namespace = normalise_namespace(namespace);
        let mut rules = Vec::new();
        for r in remaps {
            if r.from == "__ns" {
                namespace = normalise_namespace(&r.to);
            } else {
                rules.push(r.clone());
            }
        }
        Self { namespace, node: node.into(), rules }
    }

    /// `name` resolved, then replaced by the first rule whose resolved `from` equals it.
    pub fn topic(&self, name: &str) -> String {
        let r = resolve(name, &self.namespace, &self.node);
        for rule in &self.rules {
            if resolve(&rule.from, &self.namespace, &self.node) == r {
                return resolve(&rule.to, &self.namespace, &self.node);
            }
        }
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolution_and_remaps() {
        let r = Resolver::new("/", "freespace", &[]);
        assert_eq!(r.topic("~/mask"), "/freespace/mask");
        assert_eq!(r.topic("/camera/image_raw"), "/camera/image_raw");
        let rules = [parse_remap("__ns:=/robot").unwrap(), parse_remap("~/mask:=seg").unwrap(), parse_remap("/camera/image_raw:=/cam/rgb").unwrap()];
        let r = Resolver::new("/", "freespace", &rules);
        assert_eq!(r.topic("~/mask"), "/robot/seg");
        assert_eq!(r.topic("~/probability"), "/robot/freespace/probability");
        assert_eq!(r.topic("/camera/image_raw"), "/cam/rgb");
        assert_eq!(r.topic("image"), "/robot/image");
        assert!(parse_remap("nope").is_err());
    }
}
