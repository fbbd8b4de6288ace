//! `/v1/peers/sims`: the simulations and replays of the servers this one is connected to over
//! Zenoh (what the web page lists beside this server's own), as their `info` says.
//!
//! Owns the list's view: one lookup of the bus ([`crate::directory`], its cache in the API's
//! state) a second at most, shared by every caller, so that many pages polling cost the bus one
//! lookup. Read-only: the peers' simulations are controlled on their own servers.

use std::time::Duration;

use axum::extract::State;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use super::common::ApiState;

/// How long a lookup of the bus is reused.
const FRESH: Duration = Duration::from_secs(1);

/// A simulation or replay of a connected server.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PeerSimView {
    pub id: String,
    /// The server hosting it (empty for a replay).
    pub server_id: String,
    pub name: String,
    pub status: String,
    pub mode: String,
    pub real_time_factor: f64,
    pub recent_real_time_factor: f64,
    pub time_s: f64,
    pub late_steps: u64,
    /// Its recording's file name on its server, while it records.
    pub recording: String,
    /// For a replay: the recorded simulation's id.
    pub replay_of: String,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PeerSimList {
    /// This server's id (its own simulations are in `/v1/sims`, not here).
    pub server_id: String,
    pub sims: Vec<PeerSimView>,
}

fn peer_view(i: &usm_proto::v1::SimInfo) -> PeerSimView {
    PeerSimView {
        id: i.sim_id.clone(),
        server_id: i.server_id.clone(),
        name: i.name.clone(),
        status: usm_proto::vocab::status_name_of(i.status).to_owned(),
        mode: i.mode.clone(),
        real_time_factor: i.real_time_factor,
        recent_real_time_factor: i.recent_real_time_factor,
        time_s: i.time_s,
        late_steps: i.late_steps,
        recording: i.recording.clone(),
        replay_of: i.replay_of.clone(),
    }
}

/// The simulations and replays of connected servers (looked up on the bus at most once a
/// second; each answers within 2 s or is left out).
#[utoipa::path(get, path = "/v1/peers/sims", responses((status = 200, body = PeerSimList)))]
pub(super) async fn list_peer_sims(State(st): State<ApiState>) -> Json<PeerSimList> {
    let reg = &st.registry;
    let infos = st
        .peers
        .get(FRESH, || async {
            let ids = crate::directory::alive(&reg.session).await.unwrap_or_default();
            // Not this server's own simulations and replays.
            let theirs: Vec<String> =
                ids.into_iter().filter(|id| reg.get(id).is_none() && reg.replay_view(id, |_| ()).is_none()).collect();
            let mut infos = crate::directory::infos(&reg.session, theirs).await;
            infos.retain(|i| i.server_id != reg.server_id);
            infos
        })
        .await;
    Json(PeerSimList { server_id: reg.server_id.clone(), sims: infos.iter().map(peer_view).collect() })
}
