//! The router's Zenoh access control, generated from the roster.
//!
//! Zenoh checks every message a link sends (ingress) and receives (egress)
//! against rules bound to the link's certificate common name; with
//! `default_permission: "deny"`, a link with no matching rule does nothing,
//! and a link with no certificate cannot connect at all (mutual TLS). The
//! rules below let each role use exactly the keys its service uses
//! (`vtp_proto::keys` documents the layout):
//!
//! - every member may see declarations (which keys exist, liveliness) and
//!   ask who is alive: that is presence, not data; and ask the router for
//!   the authority's newest revocation list;
//! - a cell publishes only its own records, announcements and reports,
//!   declares only its own token and spool, hears only its own commits and
//!   orders;
//! - only the trainer hears episodes, answers on the jobs key and publishes
//!   job progress and commits;
//! - only the registry answers on the registry key, publishes orders and
//!   new versions, and hears reports;
//! - people (operators, fleet managers, viewers) query the trainer and
//!   registry and hear progress and new versions; what they may change is
//!   decided by the signed-request table ([`crate::policy`]).
//!
//! Zenoh reads the access control when a session opens: `vtp router`
//! rebuilds it whenever the roster changes and reopens its session with
//! it, so a holder issued or revoked takes effect within seconds.

use crate::authority::RosterEntry;
use serde_json::{Value, json};
use vtp_proto::auth::Role;
use vtp_proto::keys::Namespace;

/// One rule: a permission for messages in a direction on keys.
fn rule(id: &str, flow: &str, messages: &[&str], keys: &[String]) -> Value {
    json!({
        "id": id,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": keys,
    })
}

/// The rules a role's holder `name` gets, with their ids.
fn rules_for(namespace: &Namespace, entry: &RosterEntry) -> Vec<Value> {
    let ns = namespace.as_str();
    let key = |suffix: &str| format!("{ns}/{suffix}");
    let id = |what: &str| format!("{}-{what}", entry.name);
    let mut rules = vec![
        rule(
            &id("presence-in"),
            "ingress",
            &["declare_liveliness_subscriber", "liveliness_query"],
            &[key("**")],
        ),
        // Every member asks the router for the newest revocation list
        // (signed by the authority: whoever answers cannot forge one).
        rule(
            &id("revocations"),
            "ingress",
            &["query"],
            &[key("revocations")],
        ),
        rule(
            &id("presence-out"),
            "egress",
            &[
                "declare_subscriber",
                "declare_queryable",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "reply",
            ],
            &[key("**")],
        ),
    ];
    let people = || {
        vec![
            rule(
                &id("ask"),
                "ingress",
                &["query"],
                &[key("trainer/jobs"), key("registry")],
            ),
            rule(
                &id("listen"),
                "ingress",
                &["declare_subscriber"],
                &[key("trainer/jobs/*/progress"), key("registry/versions")],
            ),
            rule(
                &id("hear"),
                "egress",
                &["put"],
                &[key("trainer/jobs/*/progress"), key("registry/versions")],
            ),
        ]
    };
    match entry.role {
        Role::Cell => {
            let cell = |leaf: &str| key(&format!("cell/{}/{leaf}", entry.name));
            rules.extend([
                rule(
                    &id("publish"),
                    "ingress",
                    &["put"],
                    &[cell("records"), cell("announce"), cell("report")],
                ),
                rule(
                    &id("listen"),
                    "ingress",
                    &["declare_subscriber"],
                    &[cell("commit"), cell("orders")],
                ),
                rule(
                    &id("hear"),
                    "egress",
                    &["put"],
                    &[cell("commit"), cell("orders")],
                ),
                rule(
                    &id("serve-spool"),
                    "ingress",
                    &["declare_queryable", "reply"],
                    &[cell("spool")],
                ),
                rule(&id("spool-asked"), "egress", &["query"], &[cell("spool")]),
                rule(
                    &id("token"),
                    "ingress",
                    &["liveliness_token"],
                    &[cell("alive")],
                ),
                rule(&id("fetch"), "ingress", &["query"], &[key("registry")]),
            ]);
        }
        Role::Trainer => rules.extend([
            rule(
                &id("listen"),
                "ingress",
                &["declare_subscriber"],
                &[key("cell/*/records"), key("cell/*/announce")],
            ),
            rule(
                &id("hear"),
                "egress",
                &["put"],
                &[key("cell/*/records"), key("cell/*/announce")],
            ),
            rule(
                &id("ask"),
                "ingress",
                &["query"],
                &[key("cell/*/spool"), key("registry")],
            ),
            rule(
                &id("publish"),
                "ingress",
                &["put"],
                &[key("cell/*/commit"), key("trainer/jobs/*/progress")],
            ),
            rule(
                &id("serve-jobs"),
                "ingress",
                &["declare_queryable", "reply"],
                &[key("trainer/jobs")],
            ),
            rule(
                &id("jobs-asked"),
                "egress",
                &["query"],
                &[key("trainer/jobs")],
            ),
            rule(
                &id("token"),
                "ingress",
                &["liveliness_token"],
                &[key("trainer/alive")],
            ),
        ]),
        Role::Registry => rules.extend([
            rule(
                &id("serve"),
                "ingress",
                &["declare_queryable", "reply"],
                &[key("registry")],
            ),
            rule(&id("asked"), "egress", &["query"], &[key("registry")]),
            rule(
                &id("publish"),
                "ingress",
                &["put"],
                &[key("cell/*/orders"), key("registry/versions")],
            ),
            rule(
                &id("listen"),
                "ingress",
                &["declare_subscriber"],
                &[key("cell/*/report")],
            ),
            rule(&id("hear"), "egress", &["put"], &[key("cell/*/report")]),
            rule(
                &id("token"),
                "ingress",
                &["liveliness_token"],
                &[key("registry/alive")],
            ),
        ]),
        Role::Operator | Role::FleetManager | Role::Viewer => rules.extend(people()),
        // A router routes; what it serves itself (the revocation list) is
        // on its own session, which no link rule binds.
        Role::Router => {}
    }
    rules
}

/// The `access_control` section of the router's Zenoh configuration for
/// `roster` in `namespace`: deny by default, each holder's rules bound to
/// its certificate's common name.
pub fn access_control(namespace: &Namespace, roster: &[RosterEntry]) -> Value {
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for entry in roster {
        let own = rules_for(namespace, entry);
        let ids: Vec<Value> = own.iter().map(|rule| rule["id"].clone()).collect();
        rules.extend(own);
        subjects.push(json!({
            "id": entry.name.as_str(),
            "cert_common_names": [entry.common_name()],
        }));
        if !ids.is_empty() {
            policies.push(json!({
                "id": entry.name.as_str(),
                "rules": ids,
                "subjects": [entry.name.as_str()],
            }));
        }
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}
