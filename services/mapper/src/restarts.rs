//! Restarts of shape workers, seen in their heartbeats. A restarted worker (launched again by
//! the launcher after a crash or `kill -9`) numbers its messages in a later incarnation
//! (`nfslam_msgs::incarnation_of`); its first heartbeat tells the mapper to send it the jobs
//! its predecessor held. That heartbeat is an input like any other: the mapper names it in the
//! re-sent jobs (and in the next frame's outputs), so `nfslam replay --service mapper` feeds it
//! at the same point and nothing depends on the wall clock.
//!
//! A thread of its own reads the Health topic (every process beats on it once a second, and a
//! reader that falls behind would hold up every heartbeat); the main loop asks it, right
//! before deciding on a frame, for the restarts it saw up to then ([`RestartWatch::sync`]): a
//! heartbeat published before a frame is visible once that frame is.

use anyhow::{Context, Result};
use nfslam_bus::{Bus, MAX_READER_BUFFER, Subscriber, TopicOptions};
use nfslam_msgs::markers::HealthTopic;
use nfslam_msgs::{Topic, incarnation_of};
use std::collections::BTreeMap;
use std::sync::mpsc;
use std::time::Duration;

/// A shape worker that came back in a later incarnation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Restart {
    /// The worker index (`shape-worker-<worker>`).
    pub worker: u32,
    /// Its new incarnation (1 for the first restart).
    pub incarnation: u64,
    /// Sequence number of the heartbeat that showed it (the input the re-sent jobs name).
    pub health_seq: u64,
}

/// The worker index of a heartbeat's producer, if it is one of the run's `n` workers.
fn worker_of(producer: &str, n: u32) -> Option<u32> {
    producer
        .strip_prefix("shape-worker-")?
        .parse::<u32>()
        .ok()
        .filter(|&k| k < n)
}

/// Reduces heartbeats to restarts: the first heartbeat of each later incarnation of a worker.
#[derive(Debug, Default)]
pub struct RestartFilter {
    known: BTreeMap<u32, u64>,
}

impl RestartFilter {
    /// The restart a heartbeat of `producer` with sequence number `seq` shows, if any.
    pub fn observe(&mut self, producer: &str, seq: u64, n_workers: u32) -> Option<Restart> {
        let worker = worker_of(producer, n_workers)?;
        let incarnation = incarnation_of(seq);
        let known = self.known.entry(worker).or_insert(0);
        (incarnation > *known).then(|| {
            *known = incarnation;
            Restart {
                worker,
                incarnation,
                health_seq: seq,
            }
        })
    }
}

/// The Health reader thread of the mapper.
pub struct RestartWatch {
    requests: mpsc::Sender<mpsc::Sender<Result<Vec<Restart>, String>>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl std::fmt::Debug for RestartWatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RestartWatch").finish()
    }
}

impl RestartWatch {
    /// Starts the thread (its own bus node `<node>-health`) and waits until it subscribed.
    pub fn start(prefix: &str, node: &str, n_workers: u32) -> Result<Self> {
        let (requests, rx) = mpsc::channel::<mpsc::Sender<Result<Vec<Restart>, String>>>();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
        let (prefix, name) = (prefix.to_string(), format!("{node}-health"));
        let thread = std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || {
                let opts = TopicOptions {
                    subscriber_buffer: MAX_READER_BUFFER,
                    ..TopicOptions::for_topic(HealthTopic::INFO)
                };
                let sub = match Bus::new(&prefix, &name)
                    .and_then(|bus| Subscriber::<HealthTopic>::new(&bus, &opts).map(|s| (bus, s)))
                {
                    Ok(s) => {
                        let _ = ready_tx.send(Ok(()));
                        s
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.to_string()));
                        return;
                    }
                };
                let mut filter = RestartFilter::default();
                let mut seen: Vec<Restart> = Vec::new();
                let mut failed: Option<String> = None;
                let mut drain = |seen: &mut Vec<Restart>, failed: &mut Option<String>| {
                    if failed.is_some() {
                        return;
                    }
                    loop {
                        match sub.1.try_recv() {
                            Ok(Some((_, h))) => {
                                seen.extend(filter.observe(&h.producer, h.seq, n_workers));
                            }
                            Ok(None) => return,
                            Err(e) => {
                                *failed = Some(format!("reading heartbeats: {e}"));
                                return;
                            }
                        }
                    }
                };
                loop {
                    match rx.recv_timeout(Duration::from_millis(50)) {
                        Ok(answer) => {
                            drain(&mut seen, &mut failed);
                            let reply = match &failed {
                                Some(e) => Err(e.clone()),
                                None => Ok(std::mem::take(&mut seen)),
                            };
                            let _ = answer.send(reply);
                        }
                        Err(mpsc::RecvTimeoutError::Timeout) => drain(&mut seen, &mut failed),
                        Err(mpsc::RecvTimeoutError::Disconnected) => return,
                    }
                }
            })
            .context("starting the heartbeat reader thread")?;
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => anyhow::bail!("subscribing to heartbeats: {e}"),
            Err(_) => anyhow::bail!("the heartbeat reader thread ended at start-up"),
        }
        Ok(Self {
            requests,
            thread: Some(thread),
        })
    }

    /// The restarts seen since the last call, including every heartbeat published before now.
    pub fn sync(&self) -> Result<Vec<Restart>> {
        let (tx, rx) = mpsc::channel();
        self.requests
            .send(tx)
            .ok()
            .and_then(|_| rx.recv().ok())
            .context("the heartbeat reader thread ended")?
            .map_err(anyhow::Error::msg)
    }
}

impl Drop for RestartWatch {
    fn drop(&mut self) {
        // Closing the request channel ends the thread.
        let (dead, _) = mpsc::channel();
        drop(std::mem::replace(&mut self.requests, dead));
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_later_incarnation_of_a_worker_of_the_run_is_a_restart() {
        let k1 = nfslam_msgs::first_seq(1, 2);
        let mut f = RestartFilter::default();
        assert_eq!(f.observe("shape-worker-1", 5, 2), None, "first life");
        assert_eq!(f.observe("mapper", k1, 2), None, "not a worker");
        assert_eq!(f.observe("shape-worker-7", k1, 2), None, "not of this run");
        assert_eq!(
            f.observe("shape-worker-1", k1, 2),
            Some(Restart {
                worker: 1,
                incarnation: 1,
                health_seq: k1
            })
        );
        assert_eq!(f.observe("shape-worker-1", k1 + 1, 2), None, "seen");
        assert_eq!(f.observe("shape-worker-0", k1 + 1, 2).unwrap().worker, 0);
        let k3 = nfslam_msgs::first_seq(3, 2);
        assert_eq!(f.observe("shape-worker-1", k3, 2).unwrap().incarnation, 3);
    }
}
