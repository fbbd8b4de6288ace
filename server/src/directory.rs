//! What the bus says exists: the simulations and replays alive on it (their liveliness
//! tokens), this server's and its peers', and their `info`. Used by Foxglove live and by the
//! REST list of the peers' simulations (what the web page shows of connected servers).
//!
//! Owns these lookups only: plain Zenoh queries, each bounded in time and in count, and a
//! cache of a lookup's result for callers that share one; nothing of the registry. Queryables answer only their own key, never a wildcard,
//! so a simulation's info is asked for by its own key.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use usm_proto::v1;
use usm_proto::Message as _;

use crate::keys;

/// The most simulations a lookup returns.
pub const MAX_SIMS: usize = 1024;
/// How long a lookup waits for the bus.
pub const TIMEOUT: Duration = Duration::from_secs(2);

/// The ids of the simulations alive on the bus, at most [`MAX_SIMS`].
pub async fn alive(session: &zenoh::Session) -> Result<Vec<String>, zenoh::Error> {
    let prefix = format!("{}/sims/", keys::ROOT);
    let replies = session.liveliness().get(format!("{prefix}*")).timeout(TIMEOUT).await?;
    let mut ids = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Some(id) = sample.key_expr().as_str().strip_prefix(&prefix) {
                ids.push(id.to_owned());
            }
        }
        if ids.len() >= MAX_SIMS {
            break;
        }
    }
    ids.sort();
    ids.dedup();
    Ok(ids)
}

/// One simulation's info, if it answers within [`TIMEOUT`].
pub async fn info_of(session: &zenoh::Session, sim_id: &str) -> Option<v1::SimInfo> {
    let replies = session.get(keys::info(sim_id)).timeout(TIMEOUT).await.ok()?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Ok(info) = v1::SimInfo::decode(&*sample.payload().to_bytes()) {
                return Some(info);
            }
        }
    }
    None
}

/// The infos of `ids`, asked for all at once (so that the whole lookup takes at most about
/// one [`TIMEOUT`]); those that do not answer are left out.
pub async fn infos(session: &zenoh::Session, ids: Vec<String>) -> Vec<v1::SimInfo> {
    let mut set = tokio::task::JoinSet::new();
    for id in ids.into_iter().take(MAX_SIMS) {
        let s = session.clone();
        set.spawn(async move { info_of(&s, &id).await });
    }
    let mut out = Vec::new();
    while let Some(r) = set.join_next().await {
        if let Ok(Some(info)) = r {
            out.push(info);
        }
    }
    out.sort_by(|a, b| a.sim_id.cmp(&b.sim_id));
    out
}

/// The last result of a lookup, shared by its callers: at most one lookup of the bus per
/// `fresh` however many ask (the others wait for it, or take the last one).
#[derive(Debug, Default)]
pub struct Cache {
    last: tokio::sync::Mutex<Option<(Instant, Arc<Vec<v1::SimInfo>>)>>,
}

impl Cache {
    /// The last result if younger than `fresh`, else `lookup`'s.
    pub async fn get<F, Fut>(&self, fresh: Duration, lookup: F) -> Arc<Vec<v1::SimInfo>>
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Vec<v1::SimInfo>>,
    {
        let mut last = self.last.lock().await;
        if let Some((at, infos)) = &*last {
            if at.elapsed() < fresh {
                return Arc::clone(infos);
            }
        }
        let infos = Arc::new(lookup().await);
        *last = Some((Instant::now(), Arc::clone(&infos)));
        infos
    }
}
