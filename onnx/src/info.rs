//! `freespace onnx info`: a model's inputs, outputs, opset and op counts, and optionally the
//! nodes matching a text with their inputs (small initialisers shown), attributes and output
//! types.

use std::path::Path;

use crate::OnnxModel;

/// The description of `m` (loaded from `file`), one line per entry; `grep` adds the nodes whose
/// name, op or outputs contain it.
pub fn describe(m: &OnnxModel, file: &Path, grep: Option<&str>) -> Vec<String> {
    let mut lines = Vec::new();
    lines.push(format!(
        "{}: ir {} opset {} producer {} {}",
        file.display(),
        m.proto.ir_version,
        m.opset(),
        m.proto.producer_name,
        m.proto.producer_version
    ));
    for i in m.inputs() {
        lines.push(format!("  input  {i}"));
    }
    for o in m.outputs() {
        lines.push(format!("  output {o}"));
    }
    let g = m.graph();
    lines.push(format!(
        "  {} nodes, {} initializers, {} value_info",
        g.node.len(),
        g.initializer.len(),
        g.value_info.len()
    ));
    let hist: Vec<String> = m
        .op_histogram()
        .into_iter()
        .map(|(k, v)| format!("{k}:{v}"))
        .collect();
    lines.push(format!("  ops {}", hist.join(" ")));
    if let Some(pat) = grep {
        for n in &g.node {
            if n.name.contains(pat)
                || n.op_type.contains(pat)
                || n.output.iter().any(|o| o.contains(pat))
            {
                let ins: Vec<String> = n
                    .input
                    .iter()
                    .map(|i| match m.initializer(i) {
                        Some(t) => {
                            let small = crate::tensor_i64s(t)
                                .filter(|v| v.len() <= 8)
                                .map(|v| format!("={v:?}"))
                                .unwrap_or_default();
                            format!("{i}<init {:?}{small}>", t.dims)
                        }
                        None => i.clone(),
                    })
                    .collect();
                let attrs: Vec<String> = n
                    .attribute
                    .iter()
                    .map(|a| {
                        if !a.ints.is_empty() {
                            format!("{}={:?}", a.name, a.ints)
                        } else if let Some(t) = &a.t {
                            format!(
                                "{}=tensor{:?}{}",
                                a.name,
                                t.dims,
                                crate::tensor_i64s(t)
                                    .filter(|v| v.len() <= 8)
                                    .map(|v| format!("={v:?}"))
                                    .unwrap_or_default()
                            )
                        } else if !a.s.is_empty() {
                            format!("{}={}", a.name, String::from_utf8_lossy(&a.s))
                        } else {
                            format!("{}={}/{}", a.name, a.i, a.f)
                        }
                    })
                    .collect();
                let vt: Vec<String> = n
                    .output
                    .iter()
                    .map(|o| m.value_type(o).map_or(o.clone(), |v| v.to_string()))
                    .collect();
                lines.push(format!(
                    "    {} [{}] ({}) -> {} {}",
                    n.name,
                    n.op_type,
                    ins.join(", "),
                    vt.join(", "),
                    attrs.join(" ")
                ));
            }
        }
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn describes_io_ops_and_matching_nodes() {
        let m = crate::fixtures::depth("image", "depth", 2.0, 0.5);
        let lines = describe(&m, Path::new("d.onnx"), None);
        assert!(lines[0].starts_with("d.onnx: ir "), "{lines:?}");
        assert!(lines.iter().any(|l| l.starts_with("  input  ") && l.contains("image")), "{lines:?}");
        assert!(lines.iter().any(|l| l.starts_with("  output ") && l.contains("depth")), "{lines:?}");
        assert!(lines.iter().any(|l| l.starts_with("  ops ")), "{lines:?}");
        let grepped = describe(&m, Path::new("d.onnx"), Some("depth"));
        assert!(grepped.len() > lines.len(), "{grepped:?}");
        assert!(grepped[lines.len()..].iter().all(|l| l.starts_with("    ") && l.contains("depth")), "{grepped:?}");
    }
}
