//! `nfslam replay RUN.mcap --service NAME`: re-runs one service process from its recorded
//! inputs and compares what it publishes with the recorded outputs, byte for byte.
//!
//! A service names in each output header the inputs it consumed since its previous output;
//! replay publishes exactly those recorded inputs (verbatim) before waiting for the next
//! output, so the service sees its inputs in the order it consumed them during the run.
//! The recorder is replayed by feeding it every recorded message and comparing the new
//! recording with the old one topic by topic. Health messages are diagnostics (process ids,
//! wall-clock cadence) and are never compared.

use crate::graph::{self, ServiceSpec};
use anyhow::{Context, Result, bail};
use nfslam_bus::{Bus, RawPublisher, RawSubscriber, TopicOptions};
use nfslam_msgs::{TopicId, TopicInfo};
use nfslam_record::{RecordedMessage, Recording};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Child;
use std::time::Duration;

/// Arguments of `nfslam replay`.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The recording.
    pub recording: PathBuf,
    /// The service to re-run (e.g. recorder, frontend).
    #[arg(long)]
    pub service: String,
    /// Seconds to wait for each output.
    #[arg(long, default_value_t = 60.0)]
    pub timeout_s: f64,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// Extra arguments for the service after `--` (e.g. the detector's source:
    /// `nfslam replay RUN.mcap --service detector -- --masks DIR`).
    #[arg(last = true)]
    pub service_args: Vec<String>,
}

/// The first difference found.
#[derive(Debug, Serialize)]
pub struct Mismatch {
    /// Topic of the differing message.
    pub topic: String,
    /// Index of the message among the compared messages of that topic.
    pub index: usize,
    /// Frame id of the recorded message.
    pub frame_id: u64,
    /// Producer sequence number of the recorded message.
    pub seq: u64,
    /// Byte offset of the first difference (or the shorter length).
    pub first_differing_byte: usize,
    /// Recorded length.
    pub recorded_len: usize,
    /// Replayed length.
    pub replayed_len: usize,
    /// Human description.
    pub detail: String,
}

/// What replay found.
#[derive(Debug, Serialize)]
pub struct ReplayReport {
    /// The recording.
    pub recording: String,
    /// The service.
    pub service: String,
    /// Inputs published.
    pub inputs_published: usize,
    /// Outputs compared.
    pub outputs_compared: usize,
    /// Whether every output matched.
    pub identical: bool,
    /// The first mismatch, if any.
    pub first_mismatch: Option<Mismatch>,
}

fn first_difference(a: &[u8], b: &[u8]) -> usize {
    a.iter()
        .zip(b)
        .position(|(x, y)| x != y)
        .unwrap_or(a.len().min(b.len()))
}

fn mismatch(topic: &str, index: usize, rec: &RecordedMessage, replayed: Option<&[u8]>) -> Mismatch {
    match replayed {
        Some(bytes) => Mismatch {
            topic: topic.into(),
            index,
            frame_id: rec.header.frame_id,
            seq: rec.header.seq,
            first_differing_byte: first_difference(&rec.bytes, bytes),
            recorded_len: rec.bytes.len(),
            replayed_len: bytes.len(),
            detail: format!(
                "{topic} message {index} (frame {}, seq {}) differs at byte {} (recorded {} bytes, replayed {})",
                rec.header.frame_id,
                rec.header.seq,
                first_difference(&rec.bytes, bytes),
                rec.bytes.len(),
                bytes.len()
            ),
        },
        None => Mismatch {
            topic: topic.into(),
            index,
            frame_id: rec.header.frame_id,
            seq: rec.header.seq,
            first_differing_byte: 0,
            recorded_len: rec.bytes.len(),
            replayed_len: 0,
            detail: format!(
                "{topic} message {index} (frame {}, seq {}) was recorded but the replayed service did not produce it",
                rec.header.frame_id, rec.header.seq
            ),
        },
    }
}

/// The next output of topic `topic`: from what was already taken, else the first to arrive
/// within `timeout`, meanwhile taking (and keeping, per topic) whatever every other output
/// topic delivers, so that the replayed service never waits on a full reader.
fn next_output(
    subs: &BTreeMap<u8, RawSubscriber>,
    received: &mut BTreeMap<u8, std::collections::VecDeque<Vec<u8>>>,
    topic: u8,
    timeout: Duration,
) -> Result<Option<Vec<u8>>> {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        for (id, sub) in subs {
            while let Some((msg, _)) = sub.try_recv()? {
                received
                    .entry(*id)
                    .or_default()
                    .push_back(msg.bytes().to_vec());
            }
        }
        if let Some(bytes) = received.get_mut(&topic).and_then(|q| q.pop_front()) {
            return Ok(Some(bytes));
        }
        let now = std::time::Instant::now();
        if now >= deadline {
            return Ok(None);
        }
        // Wake on the wanted topic; the others are looked at again at least every 5 ms.
        if let Some((msg, _)) =
            subs[&topic].recv_timeout((deadline - now).min(Duration::from_millis(5)))?
        {
            received
                .entry(topic)
                .or_default()
                .push_back(msg.bytes().to_vec());
        }
    }
}

fn stop(child: &mut Child, wait: Duration) -> Result<std::process::ExitStatus> {
    graph::terminate(child);
    let start = std::time::Instant::now();
    loop {
        if let Some(st) = child.try_wait()? {
            return Ok(st);
        }
        if start.elapsed() > wait {
            let _ = child.kill();
            return Ok(child.wait()?);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn publishers(bus: &Bus, topics: &[&'static TopicInfo]) -> Result<BTreeMap<u8, RawPublisher>> {
    let mut out = BTreeMap::new();
    for info in topics {
        out.insert(
            info.id.0,
            RawPublisher::new(bus, info, &TopicOptions::for_topic(info))?,
        );
    }
    Ok(out)
}

fn wait_subscribed(
    pubs: &BTreeMap<u8, RawPublisher>,
    timeout: Duration,
    what: &str,
    child: &mut Child,
    log: &std::path::Path,
) -> Result<()> {
    let start = std::time::Instant::now();
    for (id, p) in pubs {
        while !p.wait_for_subscribers(1, Duration::from_millis(50)) {
            if let Some(status) = child.try_wait()? {
                bail!(
                    "{what} exited ({status}) before subscribing; last log lines ({}):\n{}",
                    log.display(),
                    graph::log_tail(log, 5)
                );
            }
            if start.elapsed() >= timeout {
                let name = nfslam_msgs::topic_by_id(TopicId(*id)).map_or("?", |t| t.name);
                bail!(
                    "{what} did not subscribe to {name} within {:.0} s",
                    timeout.as_secs_f64()
                );
            }
        }
    }
    Ok(())
}

fn by_topic(v: Vec<&RecordedMessage>) -> BTreeMap<u8, Vec<&RecordedMessage>> {
    let mut m: BTreeMap<u8, Vec<&RecordedMessage>> = BTreeMap::new();
    for x in v {
        m.entry(x.topic.id.0).or_default().push(x);
    }
    m
}

/// Replays the recorder: feed every recorded message, compare the new file topic by topic.
fn replay_recorder(
    args: &ReplayArgs,
    messages: &[RecordedMessage],
    dir: &std::path::Path,
) -> Result<ReplayReport> {
    let spec = graph::spec("recorder").expect("known service");
    let prefix = format!("nfslam-replay-{}", std::process::id());
    let out = dir.join("replayed.mcap");
    let log = dir.join("recorder.log");
    let bus = Bus::new(&prefix, "replay")?;
    let data: Vec<&RecordedMessage> = messages
        .iter()
        .filter(|m| m.topic.id != TopicId::Health)
        .collect();
    let mut topics: Vec<&'static TopicInfo> = data.iter().map(|m| m.topic).collect();
    topics.sort_by_key(|t| t.id.0);
    topics.dedup_by_key(|t| t.id.0);
    let mut pubs = publishers(&bus, &topics)?;
    // The recorder's first heartbeat says it is ready (its signal handlers are installed):
    // a recording without messages (cut before its first chunk) publishes nothing to wait on.
    let health = nfslam_bus::Subscriber::<nfslam_msgs::markers::HealthTopic>::with_defaults(&bus)?;
    let mut child = graph::spawn(
        spec,
        &[
            "--prefix".into(),
            prefix.clone(),
            "--out".into(),
            out.display().to_string(),
        ],
        &log,
        0,
    )?;
    let timeout = Duration::from_secs_f64(args.timeout_s);
    wait_subscribed(&pubs, timeout, "the recorder", &mut child, &log)?;
    let start = std::time::Instant::now();
    while health.recv_timeout(Duration::from_millis(50))?.is_none() {
        if let Some(status) = child.try_wait()? {
            bail!(
                "the recorder exited ({status}) before it was ready; last log lines ({}):\n{}",
                log.display(),
                graph::log_tail(&log, 5)
            );
        }
        if start.elapsed() >= timeout {
            bail!(
                "the recorder sent no heartbeat within {:.0} s",
                timeout.as_secs_f64()
            );
        }
    }
    drop(health); // unread heartbeats would make the recorder wait on a full buffer
    let bar = indicatif::ProgressBar::new(data.len() as u64);
    for m in &data {
        pubs.get_mut(&m.topic.id.0)
            .expect("publisher per topic")
            .publish(&m.bytes)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let status = stop(&mut child, timeout)?;
    if !status.success() {
        bail!(
            "the replayed recorder failed ({status}); its log is {}",
            log.display()
        );
    }
    let replayed = Recording::open(&out)?.messages()?;
    let old = by_topic(data.clone());
    let new = by_topic(
        replayed
            .iter()
            .filter(|m| m.topic.id != TopicId::Health)
            .collect(),
    );
    let mut first = None;
    let mut compared = 0;
    'outer: for (id, recs) in &old {
        let empty = Vec::new();
        let reps = new.get(id).unwrap_or(&empty);
        for (i, rec) in recs.iter().enumerate() {
            compared += 1;
            match reps.get(i) {
                Some(r) if r.bytes == rec.bytes => {}
                Some(r) => {
                    first = Some(mismatch(rec.topic.name, i, rec, Some(&r.bytes)));
                    break 'outer;
                }
                None => {
                    first = Some(mismatch(rec.topic.name, i, rec, None));
                    break 'outer;
                }
            }
        }
        if first.is_none() && reps.len() > recs.len() {
            let extra = reps[recs.len()];
            first = Some(Mismatch {
                topic: extra.topic.name.into(),
                index: recs.len(),
                frame_id: extra.header.frame_id,
                seq: extra.header.seq,
                first_differing_byte: 0,
                recorded_len: 0,
                replayed_len: extra.bytes.len(),
                detail: format!(
                    "the replayed recording holds {} extra {} messages",
                    reps.len() - recs.len(),
                    extra.topic.name
                ),
            });
            break;
        }
    }
    Ok(ReplayReport {
        recording: args.recording.display().to_string(),
        service: "recorder".into(),
        inputs_published: data.len(),
        outputs_compared: compared,
        identical: first.is_none(),
        first_mismatch: first,
    })
}

/// How many of its predecessors' final outputs incarnation `k` of `process` rebuilt its state
/// from, as its recorded heartbeats say (`None`: it started fresh, or the recording predates
/// restarts that resume).
fn resumed_outputs(messages: &[RecordedMessage], process: &str, k: u64) -> Option<u64> {
    messages
        .iter()
        .filter(|m| {
            m.topic.id == TopicId::Health
                && m.header.producer == process
                && nfslam_msgs::incarnation_of(m.header.seq) == k
        })
        .find_map(|m| {
            let h = nfslam_msgs::flatbuffers::root::<nfslam_msgs::Health>(&m.bytes).ok()?;
            u64::try_from(h.resumed_outputs()).ok()
        })
}

/// Replays a processing service from the input references of its recorded outputs, one
/// process per recorded incarnation: a service restarted during the run is restarted at the
/// same output, with the same incarnation and the same resume point (from its heartbeats), so
/// its later outputs are compared too. After each output's inputs the replay declares that
/// frame's inputs complete (`control/complete`): a service that would have waited for an
/// optional input (the front-end for detections) decides as it did in the run. `process` is
/// the producer name of the outputs (the service name, or `shape-worker-<k>`) and `extra` the
/// arguments that make the process that one (`--index k`); `incarnation` replays only the
/// outputs of that life of the process.
#[allow(clippy::too_many_arguments)]
fn replay_service(
    args: &ReplayArgs,
    spec: &'static ServiceSpec,
    process: &str,
    extra: &[String],
    incarnation: Option<u64>,
    messages: &[RecordedMessage],
    dir: &std::path::Path,
) -> Result<ReplayReport> {
    let inputs = spec.inputs.unwrap_or(&[]);
    if inputs.is_empty() {
        bail!(
            "{} is a source (it reads no topic): there is nothing to replay it from; replay a service that consumes its output instead",
            spec.name
        );
    }
    let outputs: Vec<&RecordedMessage> = messages
        .iter()
        .filter(|m| spec.outputs.contains(&m.topic.id) && m.header.producer == process)
        .filter(|m| incarnation.is_none_or(|i| nfslam_msgs::incarnation_of(m.header.seq) == i))
        .collect();
    if outputs.is_empty() {
        bail!(
            "{}: the recording holds no output of {process}",
            args.recording.display()
        );
    }
    // Recorded inputs by (topic, producer sequence number); each life is fed what its own
    // outputs name (a restarted service consumes its predecessor's unfinished inputs again).
    let index = nfslam_record::feed::InputIndex::new(messages, inputs);
    // Outputs by incarnation, in recording order.
    let mut lives: Vec<(u64, Vec<&RecordedMessage>)> = Vec::new();
    for o in &outputs {
        let k = nfslam_msgs::incarnation_of(o.header.seq);
        match lives.last_mut() {
            Some((last, v)) if *last == k => v.push(o),
            _ => lives.push((k, vec![o])),
        }
    }
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let mut published = 0;
    let mut compared = 0;
    let mut first = None;
    let mut index_per_topic: BTreeMap<u8, usize> = BTreeMap::new();
    let bar = indicatif::ProgressBar::new(outputs.len() as u64);
    'lives: for (life, (k, outs)) in lives.iter().enumerate() {
        // A fresh bus per incarnation: its publishers keep nothing of the previous one.
        let prefix = format!("nfslam-replay-{}-{process}-{k}", std::process::id());
        let bus = Bus::new(&prefix, "replay")?;
        // Only the topics the service actually consumed: a publisher on a topic that had none
        // during the run (e.g. detections without a detector) would change its behaviour.
        let consumed: std::collections::BTreeSet<u8> = outs
            .iter()
            .flat_map(|o| o.header.inputs.iter().map(|(t, _)| t.0))
            .collect();
        let input_topics: Vec<&'static TopicInfo> = inputs
            .iter()
            .filter(|id| consumed.contains(&id.0))
            .filter_map(|id| nfslam_msgs::topic_by_id(*id))
            .collect();
        let mut pubs = publishers(&bus, &input_topics)?;
        let complete = nfslam_bus::AckPublisher::new(&bus, "complete")?;
        let mut subs = BTreeMap::new();
        for id in spec.outputs {
            let info = nfslam_msgs::topic_by_id(*id).expect("registered");
            subs.insert(
                id.0,
                RawSubscriber::new(&bus, info, &TopicOptions::for_topic(info))?,
            );
        }
        let log = dir.join(format!("{process}-{k}.log"));
        let mut service_args = vec!["--prefix".to_string(), prefix.clone()];
        service_args.extend(extra.iter().cloned());
        service_args.extend(args.service_args.iter().cloned());
        let mut env = vec![(
            nfslam_bus::runtime::COMPLETE_INPUTS_ENV.to_string(),
            "1".to_string(),
        )];
        if *k > 0
            && let Some(n) = resumed_outputs(messages, process, *k)
        {
            env.push((
                nfslam_bus::runtime::RESUME_RECORDING_ENV.into(),
                args.recording.display().to_string(),
            ));
            env.push((
                nfslam_bus::runtime::RESUME_OUTPUTS_ENV.into(),
                n.to_string(),
            ));
        }
        let mut child = graph::spawn_with(spec, &service_args, &log, *k, &env)?;
        wait_subscribed(&pubs, timeout, process, &mut child, &log)?;
        let mut feed = index.life();
        // Outputs taken from every output topic as they come, compared per topic in order:
        // the recording interleaves topics as the recorder happened to drain them, not as the
        // service published them, and a reader left undrained would block the service.
        let mut received: BTreeMap<u8, std::collections::VecDeque<Vec<u8>>> = BTreeMap::new();
        for out in outs {
            let fed = match feed.inputs_of(out) {
                Ok(fed) => fed,
                Err(e) => {
                    let _ = child.kill();
                    let _ = child.wait();
                    bail!("{}: {process} consumed {e}", args.recording.display());
                }
            };
            for input in fed {
                pubs.get_mut(&input.topic.id.0)
                    .with_context(|| format!("{} consumed a topic it does not declare", spec.name))?
                    .publish(&input.bytes)?;
                published += 1;
            }
            complete.ack(out.header.frame_id)?;
            let index = index_per_topic.entry(out.topic.id.0).or_default();
            let got = next_output(&subs, &mut received, out.topic.id.0, timeout)?;
            compared += 1;
            match got {
                Some(bytes) if bytes == out.bytes => {}
                Some(bytes) => {
                    first = Some(mismatch(out.topic.name, *index, out, Some(&bytes)));
                }
                None => {
                    first = Some(mismatch(out.topic.name, *index, out, None));
                }
            }
            *index += 1;
            bar.inc(1);
            if first.is_some() {
                let _ = stop(&mut child, Duration::from_secs(10))?;
                break 'lives;
            }
        }
        if life + 1 < lives.len() {
            // The recorded process died here: so does the replayed one (what it would still
            // have published was not recorded).
            let _ = child.kill();
            let _ = child.wait();
        } else {
            let _ = stop(&mut child, Duration::from_secs(10))?;
        }
    }
    bar.finish_and_clear();
    Ok(ReplayReport {
        recording: args.recording.display().to_string(),
        service: process.into(),
        inputs_published: published,
        outputs_compared: compared,
        identical: first.is_none(),
        first_mismatch: first,
    })
}

/// Replays shape workers one by one (each fits only the jobs that name it, so each replays
/// alone): worker `index`, or every `shape-worker-<k>` that published in the recording, each
/// life of a restarted worker apart (a worker keeps no state across jobs but the jobs it
/// holds, which a restart loses). One report over all of them.
fn replay_workers(
    args: &ReplayArgs,
    spec: &'static ServiceSpec,
    index: Option<u32>,
    messages: &[RecordedMessage],
    dir: &std::path::Path,
) -> Result<ReplayReport> {
    let indices: std::collections::BTreeSet<u32> = match index {
        Some(k) => [k].into(),
        None => messages
            .iter()
            .filter_map(|m| m.header.producer.strip_prefix("shape-worker-"))
            .filter_map(|k| k.parse().ok())
            .collect(),
    };
    if indices.is_empty() {
        bail!(
            "{}: the recording holds no output of a shape worker",
            args.recording.display()
        );
    }
    let mut all = ReplayReport {
        recording: args.recording.display().to_string(),
        service: args.service.clone(),
        inputs_published: 0,
        outputs_compared: 0,
        identical: true,
        first_mismatch: None,
    };
    let lives: Vec<(u32, u64)> = indices
        .iter()
        .flat_map(|&k| {
            let process = format!("shape-worker-{k}");
            let lives: std::collections::BTreeSet<u64> = messages
                .iter()
                .filter(|m| spec.outputs.contains(&m.topic.id) && m.header.producer == process)
                .map(|m| nfslam_msgs::incarnation_of(m.header.seq))
                .collect();
            lives.into_iter().map(move |i| (k, i))
        })
        .collect();
    if lives.is_empty() {
        bail!(
            "{}: the recording holds no output of shape worker(s) {indices:?}",
            args.recording.display()
        );
    }
    for (k, life) in lives {
        let process = format!("shape-worker-{k}");
        let extra = ["--index".to_string(), k.to_string()];
        let r = replay_service(args, spec, &process, &extra, Some(life), messages, dir)?;
        all.inputs_published += r.inputs_published;
        all.outputs_compared += r.outputs_compared;
        if !r.identical {
            all.identical = false;
            all.first_mismatch = r.first_mismatch.map(|mut m| {
                m.detail = format!("{process} (incarnation {life}): {}", m.detail);
                m
            });
            break;
        }
    }
    Ok(all)
}

/// The mapper's object-pipeline arguments of a run, read from its recording: the shape workers
/// (every worker of a run beats from its start: one heartbeat producer `shape-worker-<k>` each)
/// and the fit configuration of its jobs. Any rate will do: the replayed mapper applies the
/// shape results it is fed, which are those the run applied.
fn mapper_args(messages: &[RecordedMessage]) -> Result<Vec<String>> {
    use nfslam_msgs::Topic;
    let workers: std::collections::BTreeSet<&str> = messages
        .iter()
        .filter(|m| m.topic.id == TopicId::Health)
        .map(|m| m.header.producer.as_str())
        .filter(|p| p.starts_with("shape-worker-"))
        .collect();
    if workers.is_empty() {
        return Ok(Vec::new());
    }
    let mut args = vec!["--shape-workers".to_string(), workers.len().to_string()];
    if let Some(job) = messages.iter().find(|m| m.topic.id == TopicId::ShapeJob) {
        let root = nfslam_msgs::markers::ShapeJobTopic::root(&job.bytes)
            .context("re-reading a recorded ShapeJob")?;
        let config = match root.config() {
            nfslam_msgs::ShapeConfig::NfMask => "nf-mask",
            nfslam_msgs::ShapeConfig::Dsp => "dsp",
            nfslam_msgs::ShapeConfig::DspStereo => "dsp-stereo",
            nfslam_msgs::ShapeConfig::Surface => "surface",
            _ => "nf",
        };
        args.extend(["--shape-config".to_string(), config.to_string()]);
    }
    Ok(args)
}

/// Runs `nfslam replay`.
pub fn run(args: ReplayArgs) -> Result<()> {
    // `shape-worker-<k>`: that worker alone; `shape-worker`: every worker of the recording.
    let (service, index) = match args.service.rsplit_once('-') {
        Some((base, k)) if base == "shape-worker" => (
            base,
            Some(k.parse::<u32>().with_context(|| {
                format!(
                    "--service {}: the worker index must be a number",
                    args.service
                )
            })?),
        ),
        _ => (args.service.as_str(), None),
    };
    let spec = graph::spec(service).with_context(|| {
        format!(
            "unknown service {:?} (known: {})",
            args.service,
            graph::SERVICES
                .iter()
                .map(|s| s.name)
                .collect::<Vec<_>>()
                .join(", ")
        )
    })?;
    let recording = Recording::open(&args.recording)?;
    for w in recording.warnings() {
        eprintln!("warning: {w}");
    }
    let messages = recording.messages()?;
    let dir = std::env::temp_dir().join(format!("nfslam-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let report = if spec.name == "recorder" {
        replay_recorder(&args, &messages, &dir)?
    } else if spec.name == "shape-worker" {
        replay_workers(&args, spec, index, &messages, &dir)?
    } else if spec.name == "mapper" {
        let extra = mapper_args(&messages)?;
        replay_service(&args, spec, spec.name, &extra, None, &messages, &dir)?
    } else {
        replay_service(&args, spec, spec.name, &[], None, &messages, &dir)?
    };
    let _ = std::fs::remove_dir_all(&dir);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else if report.identical {
        println!(
            "replay of {} from {}: {} outputs identical ({} inputs published)",
            report.service, report.recording, report.outputs_compared, report.inputs_published
        );
    } else if let Some(m) = &report.first_mismatch {
        println!(
            "replay of {} from {}: MISMATCH: {}",
            report.service, report.recording, m.detail
        );
    }
    if !report.identical {
        bail!("replay of {} differs from the recording", report.service);
    }
    Ok(())
}
