//! Training-speed probe for DeepLabV3-MobileNetV2 in candle: forward and forward + backward of
//! the free-space loss on random weights, at a given input size, batch and freezing point.
//!
//! `RAYON_NUM_THREADS=1 cargo run --release -p freespace-train --example deeplab_speed -- SIZE BATCH TRAIN_FROM ITERS`
//! prints seconds per batch, images/s and the process's peak resident memory (`VmHWM`).

use freespace_train::candle_core::{Device, Tensor};
use freespace_train::deeplab::{self, DeeplabConfig};
use freespace_train::trainer::cross_entropy;

fn peak_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|v| v.parse().ok())
        .collect();
    let (size, batch, from, iters) = (
        a.first().copied().unwrap_or(321),
        a.get(1).copied().unwrap_or(2),
        a.get(2).copied().unwrap_or(deeplab::DEFAULT_TRAIN_FROM),
        a.get(3).copied().unwrap_or(2),
    );
    let mut cfg = DeeplabConfig::new(vec![4, 7, 12, 14, 29, 53, 55]);
    cfg.train_from_block = from;
    let p = cfg.init(0)?;
    let mut rng = freespace_train::rng::Rng::new(1);
    let n = batch * 3 * size * size;
    let x = Tensor::from_vec(
        (0..n)
            .map(|_| rng.uniform() * 2.0 - 1.0)
            .collect::<Vec<f32>>(),
        (batch, 3, size, size),
        &Device::Cpu,
    )?;
    let targets: Vec<u8> = (0..batch * size * size)
        .map(|i| {
            if (i / size) % size > size / 2 {
                freespace_train::data::FREE
            } else {
                0
            }
        })
        .collect();
    println!(
        "size {size} batch {batch} train_from_block {from}: {} of {} parameters trainable",
        p.count_trainable(),
        p.iter().map(|(_, v)| v.elem_count()).sum::<usize>()
    );
    for it in 0..iters {
        let t0 = std::time::Instant::now();
        let logits = deeplab::forward(&cfg, &p, &x)?;
        let loss = cross_entropy(&logits, &targets, size, 0.0)?;
        let tf = t0.elapsed().as_secs_f64();
        let g = loss.backward()?;
        let tb = t0.elapsed().as_secs_f64();
        drop(g);
        println!(
            "iter {it}: forward {tf:.2} s, forward+backward {tb:.2} s = {:.3} images/s; peak RSS {:.0} MiB",
            batch as f64 / tb,
            peak_mib()
        );
    }
    Ok(())
}
