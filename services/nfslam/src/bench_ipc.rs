//! `nfslam bench ipc`: one-way latency and throughput of 1241x376 stereo frames between two
//! processes, through the zero-copy bus and through a Unix-domain socket that copies the same
//! bytes, measured in the same run. Both sides stamp CLOCK_MONOTONIC, which is shared by every
//! process of the machine: latency = receive stamp - send stamp of the same frame.

use anyhow::{Context, Result, bail};
use nfslam_bus::{
    AckPublisher, AckSubscriber, Bus, MessageMeta, Publisher, RawSubscriber, Subscriber,
    TopicOptions,
};
use nfslam_geometry::{GreyImage, StereoCamera};
use nfslam_msgs::markers::StereoFrameTopic;
use nfslam_msgs::{Topic, build};
use serde::Serialize;
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

/// Arguments of `nfslam bench ipc`.
#[derive(clap::Args, Debug)]
pub struct IpcArgs {
    /// Frames per measurement.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Frames sent before measuring.
    #[arg(long, default_value_t = 30)]
    pub warmup: usize,
    /// Repeat the whole measurement this many times (the machine is noisy: the summary gives
    /// the median over runs of each run's p50 and ratio).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// Hold a CPU wake-up latency request (Linux PM QoS, microseconds; 0 = idle CPUs poll
    /// instead of halting) during the measurement, as a latency-tuned deployment does (launch
    /// config `cpu_latency_us`). Needs write access to /dev/cpu_dma_latency.
    #[arg(long)]
    pub cpu_latency_us: Option<u32>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of the hidden peer process.
#[derive(clap::Args, Debug)]
pub struct PeerArgs {
    /// bus or socket.
    #[arg(long)]
    pub mode: String,
    /// Bus prefix or socket path.
    #[arg(long)]
    pub address: String,
    /// Frames to receive.
    #[arg(long)]
    pub frames: usize,
    /// Where to write the receive stamps (little-endian u64 per frame).
    #[arg(long)]
    pub out: PathBuf,
    /// Acknowledge every frame (latency mode) or not (throughput mode).
    #[arg(long)]
    pub ack: bool,
    /// Reference only: poll instead of sleeping on the event (isolates the wake-up cost).
    #[arg(long)]
    pub poll: bool,
}

fn mono_ns() -> u64 {
    let t = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC).expect("CLOCK_MONOTONIC");
    t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
}

/// Latency percentiles in microseconds.
#[derive(Debug, Serialize)]
pub struct Latency {
    /// Median.
    pub p50_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// Mean.
    pub mean_us: f64,
}

fn latency(send: &[u64], recv: &[u64]) -> Latency {
    let mut d: Vec<f64> = send
        .iter()
        .zip(recv)
        .map(|(s, r)| (*r as f64 - *s as f64) / 1000.0)
        .collect();
    d.sort_by(f64::total_cmp);
    let pick = |q: f64| d[((d.len() as f64 - 1.0) * q).round() as usize];
    Latency {
        p50_us: pick(0.5),
        p99_us: pick(0.99),
        mean_us: d.iter().sum::<f64>() / d.len() as f64,
    }
}

/// One transport's figures.
#[derive(Debug, Serialize)]
pub struct Transport {
    /// One-way latency with one frame in flight.
    pub latency: Latency,
    /// Frames per second back to back.
    pub throughput_fps: f64,
    /// Megabytes (1e6) per second back to back.
    pub throughput_mb_s: f64,
}

/// The report.
#[derive(Debug, Serialize)]
pub struct IpcReport {
    /// Bytes of one StereoFrame message (two 1241x376 grey images plus header).
    pub frame_bytes: usize,
    /// Frames per measurement.
    pub frames: usize,
    /// The zero-copy bus.
    pub bus: Transport,
    /// The Unix-domain-socket baseline.
    pub socket: Transport,
    /// Socket p50 latency / bus p50 latency.
    pub latency_ratio_p50: f64,
    /// Bus throughput / socket throughput.
    pub throughput_ratio: f64,
    /// Reference only: bus latency with a polling reader (no wake-up), which isolates the
    /// transport cost from the operating system's wake-up of a sleeping process.
    pub bus_polling_reader_latency: Latency,
    /// Median cost of building a frame in shared memory and sending it (publisher side), µs.
    pub publish_p50_us: f64,
    /// The same with a second subscriber (e.g. the recorder) attached, µs.
    pub publish_with_recorder_p50_us: f64,
    /// 1-minute load average when the run started (`/proc/loadavg`; the context of the figures).
    pub load_average_1m: Option<f64>,
    /// The PM QoS CPU wake-up latency held during the run, if any (µs).
    pub cpu_latency_us: Option<u32>,
}

/// Several runs and their medians.
#[derive(Debug, Serialize)]
pub struct IpcSummary {
    /// Each run.
    pub runs: Vec<IpcReport>,
    /// Median over runs of the bus p50 latency, µs.
    pub bus_p50_us_median: f64,
    /// Median over runs of the socket p50 latency, µs.
    pub socket_p50_us_median: f64,
    /// Median over runs of the same-run ratio socket p50 / bus p50.
    pub latency_ratio_p50_median: f64,
    /// Runs in which the bus p50 was under 20 µs and at least 10x below the socket's.
    pub runs_meeting_target: usize,
}

fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

fn median_of(v: impl Iterator<Item = f64>) -> f64 {
    let mut v: Vec<f64> = v.collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn frame_images(k: usize) -> (GreyImage, GreyImage) {
    let (w, h) = (1241u32, 376u32);
    let mk = |off: usize| {
        let data = (0..(w * h) as usize)
            .map(|i| ((i % w as usize) ^ (i / w as usize) ^ (k + off)) as u8)
            .collect();
        GreyImage::from_vec(w, h, data).expect("sized")
    };
    (mk(0), mk(17))
}

fn spawn_peer(
    mode: &str,
    address: &str,
    frames: usize,
    out: &std::path::Path,
    ack: bool,
    poll: bool,
) -> Result<Child> {
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.args([
        "bench-ipc-peer",
        "--mode",
        mode,
        "--address",
        address,
        "--frames",
    ])
    .arg(frames.to_string())
    .arg("--out")
    .arg(out)
    .stdin(Stdio::null());
    if ack {
        cmd.arg("--ack");
    }
    if poll {
        cmd.arg("--poll");
    }
    cmd.spawn()
        .context("cannot start the benchmark peer process")
}

fn read_stamps(path: &std::path::Path, n: usize) -> Result<Vec<u64>> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("peer wrote no stamps to {}", path.display()))?;
    if bytes.len() != n * 8 {
        bail!(
            "{}: expected {n} stamps, found {}",
            path.display(),
            bytes.len() / 8
        );
    }
    Ok(bytes
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().expect("8")))
        .collect())
}

fn wait_peer(mut child: Child) -> Result<()> {
    let status = child.wait()?;
    if !status.success() {
        bail!("benchmark peer failed: {status}");
    }
    Ok(())
}

/// Bus side: returns (send stamps, recv stamps, publish durations in µs).
fn bus_pass(
    total: usize,
    ack: bool,
    extra_subscriber: bool,
    poll: bool,
    dir: &std::path::Path,
) -> Result<(Vec<u64>, Vec<u64>, Vec<f64>)> {
    let tag = match (ack, poll) {
        (_, true) => "poll",
        (true, false) => "lat",
        (false, false) => "tput",
    };
    let prefix = format!("nfslam-bench-{}-{tag}", std::process::id());
    let bus = Bus::new(&prefix, "bench")?;
    let opts = TopicOptions {
        subscriber_buffer: 4,
        ..TopicOptions::for_topic(StereoFrameTopic::INFO)
    };
    let mut publisher = Publisher::<StereoFrameTopic>::new(&bus, "bench", &opts)?;
    let mut acks = if ack {
        Some(AckSubscriber::new(&bus, "bench")?)
    } else {
        None
    };
    let _extra = if extra_subscriber {
        Some(RawSubscriber::new(&bus, StereoFrameTopic::INFO, &opts)?)
    } else {
        None
    };
    let out = dir.join(format!("bus-{tag}.stamps"));
    let child = spawn_peer("bus", &prefix, total, &out, ack, poll)?;
    let want = 1 + usize::from(extra_subscriber);
    if !publisher.wait_for_subscribers(want, Duration::from_secs(20)) {
        bail!("benchmark peer did not subscribe");
    }
    let cam = StereoCamera::kitti_00();
    let frames: Vec<_> = (0..4).map(frame_images).collect();
    let mut send = Vec::with_capacity(total);
    let mut publish_us = Vec::with_capacity(total);
    for k in 0..total {
        let (l, r) = &frames[k % frames.len()];
        let t0 = mono_ns();
        let meta = MessageMeta {
            frame_id: k as u64,
            stamp_ns: k as u64,
            inputs: &[],
        };
        let prepared =
            publisher.prepare(&meta, |fbb, h| build::stereo_frame(fbb, h, &cam, l, r))?;
        let t = mono_ns();
        prepared.send()?;
        publish_us.push((mono_ns() - t0) as f64 / 1000.0);
        send.push(t);
        if let Some(a) = acks.as_mut()
            && !a.wait_for(k as u64, Duration::from_secs(10))?
        {
            bail!("benchmark peer stopped acknowledging at frame {k}");
        }
        if let Some(x) = &_extra {
            while x.try_recv()?.is_some() {}
        }
    }
    wait_peer(child)?;
    Ok((send, read_stamps(&out, total)?, publish_us))
}

fn socket_pass(
    total: usize,
    ack: bool,
    dir: &std::path::Path,
    bytes: &[u8],
) -> Result<(Vec<u64>, Vec<u64>)> {
    let path = dir.join(format!("bench-{}.sock", if ack { "lat" } else { "tput" }));
    let _ = std::fs::remove_file(&path);
    let listener =
        UnixListener::bind(&path).with_context(|| format!("cannot bind {}", path.display()))?;
    let out = dir.join(format!("sock-{}.stamps", if ack { "lat" } else { "tput" }));
    let child = spawn_peer(
        "socket",
        &path.display().to_string(),
        total,
        &out,
        ack,
        false,
    )?;
    let (mut stream, _) = listener.accept()?;
    let mut send = Vec::with_capacity(total);
    let len = (bytes.len() as u64).to_le_bytes();
    let mut one = [0u8; 1];
    for _ in 0..total {
        let t = mono_ns();
        stream.write_all(&len)?;
        stream.write_all(bytes)?;
        send.push(t);
        if ack {
            stream.read_exact(&mut one)?;
        }
    }
    wait_peer(child)?;
    Ok((send, read_stamps(&out, total)?))
}

/// The peer process: receives frames, stamps them, writes the stamps.
pub fn peer(args: PeerArgs) -> Result<()> {
    let mut stamps = Vec::with_capacity(args.frames * 8);
    match args.mode.as_str() {
        "bus" => {
            let bus = Bus::new(&args.address, "bench-peer")?;
            let opts = TopicOptions {
                subscriber_buffer: 4,
                ..TopicOptions::for_topic(StereoFrameTopic::INFO)
            };
            let sub = Subscriber::<StereoFrameTopic>::new(&bus, &opts)?;
            let acks = if args.ack {
                Some(AckPublisher::new(&bus, "bench")?)
            } else {
                None
            };
            for _ in 0..args.frames {
                let (msg, header) = if args.poll {
                    let start = std::time::Instant::now();
                    loop {
                        if let Some(m) = sub.try_recv()? {
                            break m;
                        }
                        if start.elapsed() > Duration::from_secs(20) {
                            bail!("benchmark peer: no frame within 20 s");
                        }
                        std::hint::spin_loop();
                    }
                } else {
                    sub.recv_timeout(Duration::from_secs(20))?
                        .context("benchmark peer: no frame within 20 s")?
                };
                let t = mono_ns();
                // Read the message in place, as a consumer would.
                let root = msg.root();
                std::hint::black_box(root.left().width());
                stamps.extend_from_slice(&t.to_le_bytes());
                drop(msg);
                if let Some(a) = &acks {
                    a.ack(header.frame_id)?;
                }
            }
        }
        "socket" => {
            let mut stream = UnixStream::connect(&args.address)?;
            let mut len = [0u8; 8];
            let mut buf = Vec::new();
            for _ in 0..args.frames {
                stream.read_exact(&mut len)?;
                buf.resize(u64::from_le_bytes(len) as usize, 0);
                stream.read_exact(&mut buf)?;
                let t = mono_ns();
                let root = StereoFrameTopic::root(&buf)
                    .map_err(|e| anyhow::anyhow!("socket peer: {e}"))?;
                std::hint::black_box(root.left().width());
                stamps.extend_from_slice(&t.to_le_bytes());
                if args.ack {
                    stream.write_all(&[1])?;
                }
            }
        }
        m => bail!("unknown peer mode {m}"),
    }
    std::fs::write(&args.out, stamps)?;
    Ok(())
}

fn throughput(send: &[u64], recv: &[u64], bytes: usize) -> (f64, f64) {
    let span = (recv[recv.len() - 1] - send[0]) as f64 / 1e9;
    let fps = send.len() as f64 / span;
    (fps, fps * bytes as f64 / 1e6)
}

/// Runs the benchmark.
pub fn run(args: IpcArgs) -> Result<()> {
    if args.frames < 10 {
        bail!("--frames must be at least 10");
    }
    if args.repeat == 0 {
        bail!("--repeat must be at least 1");
    }
    let _qos = match args.cpu_latency_us {
        Some(us) => Some(
            nfslam_bus::runtime::CpuLatencyRequest::hold(us).with_context(|| {
                format!(
                    "--cpu-latency-us {us}: cannot write {}",
                    nfslam_bus::runtime::CpuLatencyRequest::DEVICE
                )
            })?,
        ),
        None => None,
    };
    let mut runs = Vec::with_capacity(args.repeat);
    for _ in 0..args.repeat {
        let report = measure(&args)?;
        if !args.json {
            print_report(&report);
        }
        runs.push(report);
    }
    let summary = IpcSummary {
        bus_p50_us_median: median_of(runs.iter().map(|r| r.bus.latency.p50_us)),
        socket_p50_us_median: median_of(runs.iter().map(|r| r.socket.latency.p50_us)),
        latency_ratio_p50_median: median_of(runs.iter().map(|r| r.latency_ratio_p50)),
        runs_meeting_target: runs
            .iter()
            .filter(|r| r.bus.latency.p50_us < 20.0 && r.latency_ratio_p50 >= 10.0)
            .count(),
        runs,
    };
    if args.json {
        if summary.runs.len() == 1 {
            println!("{}", serde_json::to_string_pretty(&summary.runs[0])?);
        } else {
            println!("{}", serde_json::to_string_pretty(&summary)?);
        }
    } else if summary.runs.len() > 1 {
        println!(
            "over {} runs: bus p50 median {:.1} us, socket p50 median {:.1} us, ratio median {:.1}x; {} of {} runs meet p50 < 20 us and >= 10x",
            summary.runs.len(),
            summary.bus_p50_us_median,
            summary.socket_p50_us_median,
            summary.latency_ratio_p50_median,
            summary.runs_meeting_target,
            summary.runs.len()
        );
    }
    Ok(())
}

/// One complete measurement (bus latency, with a recorder, polling reference, throughput, and
/// the socket baseline), all in this run.
fn measure(args: &IpcArgs) -> Result<IpcReport> {
    let load_average_1m = load_average();
    let dir = std::env::temp_dir().join(format!("nfslam-bench-ipc-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let total = args.frames + args.warmup;
    let w = args.warmup;
    let bar = indicatif::ProgressBar::new(6);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:20}] {pos}/{len}").expect("template"),
    );

    // The exact bytes the socket baseline sends: one StereoFrame message.
    let cam = StereoCamera::kitti_00();
    let (l, r) = frame_images(0);
    let mut fbb = flatbuffers::FlatBufferBuilder::new();
    let header = nfslam_bus::build_header(&mut fbb, "bench", 0, &MessageMeta::default());
    let root = build::stereo_frame(&mut fbb, header, &cam, &l, &r);
    fbb.finish(root, None);
    let bytes = fbb.finished_data().to_vec();

    bar.set_message("bus latency");
    let (bs, br, pub1) = bus_pass(total, true, false, false, &dir)?;
    bar.inc(1);
    bar.set_message("bus latency + recorder");
    let (_, _, pub2) = bus_pass(total, true, true, false, &dir)?;
    bar.inc(1);
    bar.set_message("bus latency, polling reader");
    let (ps, pr, _) = bus_pass(total, true, false, true, &dir)?;
    bar.inc(1);
    bar.set_message("bus throughput");
    let (ts, tr, _) = bus_pass(total, false, false, false, &dir)?;
    bar.inc(1);
    bar.set_message("socket latency");
    let (ss, sr) = socket_pass(total, true, &dir, &bytes)?;
    bar.inc(1);
    bar.set_message("socket throughput");
    let (us, ur) = socket_pass(total, false, &dir, &bytes)?;
    bar.finish_and_clear();
    let _ = std::fs::remove_dir_all(&dir);

    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (bfps, bmb) = throughput(&ts[w..], &tr[w..], bytes.len());
    let (sfps, smb) = throughput(&us[w..], &ur[w..], bytes.len());
    let bus = Transport {
        latency: latency(&bs[w..], &br[w..]),
        throughput_fps: bfps,
        throughput_mb_s: bmb,
    };
    let socket = Transport {
        latency: latency(&ss[w..], &sr[w..]),
        throughput_fps: sfps,
        throughput_mb_s: smb,
    };
    let report = IpcReport {
        frame_bytes: bytes.len(),
        frames: args.frames,
        latency_ratio_p50: socket.latency.p50_us / bus.latency.p50_us,
        throughput_ratio: bus.throughput_fps / socket.throughput_fps,
        bus,
        socket,
        bus_polling_reader_latency: latency(&ps[w..], &pr[w..]),
        publish_p50_us: median(&pub1[w..]),
        publish_with_recorder_p50_us: median(&pub2[w..]),
        load_average_1m,
        cpu_latency_us: args.cpu_latency_us,
    };
    Ok(report)
}

fn print_report(report: &IpcReport) {
    {
        if let Some(l) = report.load_average_1m {
            println!("load average (1 min) at start: {l:.2}");
        }
        if let Some(us) = report.cpu_latency_us {
            println!("PM QoS CPU wake-up latency held: {us} us");
        }
        println!(
            "stereo frame message: {} bytes, {} frames per measurement",
            report.frame_bytes, report.frames
        );
        println!(
            "{:<22} {:>10} {:>10} {:>10} {:>12} {:>10}",
            "transport", "p50 us", "p99 us", "mean us", "frames/s", "MB/s"
        );
        for (name, t) in [
            ("iceoryx2 zero-copy", &report.bus),
            ("unix socket (copy)", &report.socket),
        ] {
            println!(
                "{:<22} {:>10.1} {:>10.1} {:>10.1} {:>12.0} {:>10.0}",
                name,
                t.latency.p50_us,
                t.latency.p99_us,
                t.latency.mean_us,
                t.throughput_fps,
                t.throughput_mb_s
            );
        }
        println!(
            "reference, polling reader (no wake-up): p50 {:.1} us, p99 {:.1} us",
            report.bus_polling_reader_latency.p50_us, report.bus_polling_reader_latency.p99_us
        );
        println!(
            "latency ratio socket/bus (p50): {:.1}x",
            report.latency_ratio_p50
        );
        println!(
            "throughput ratio bus/socket: {:.1}x",
            report.throughput_ratio
        );
        println!(
            "publisher cost per frame (build in shm + send), p50: {:.0} us alone, {:.0} us with a recorder subscribed",
            report.publish_p50_us, report.publish_with_recorder_p50_us
        );
    }
}
