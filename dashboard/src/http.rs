//! The page's HTTP side: the three files of the page, the current view as
//! JSON (`/api/fleet`, the same data the events carry) and the event
//! stream (`/events`). GET only; nothing it serves changes the fleet.

use axum::Router;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, watch};
use tokio_util::sync::CancellationToken;

/// Most pages open at once, each holding one event stream: a page beyond
/// them is answered 503 (and its browser retries), so a stuck or hostile
/// client cannot hold the server's memory.
pub const MAX_EVENT_STREAMS: usize = 64;
/// A comment line on an idle stream this often, so that proxies and
/// browsers keep it open and a dead one is noticed.
const KEEP_ALIVE: Duration = Duration::from_secs(15);

const INDEX_HTML: &str = include_str!("page/index.html");
const APP_JS: &str = include_str!("page/app.js");
const STYLE_CSS: &str = include_str!("page/style.css");

#[derive(Clone)]
struct Page {
    /// The newest view, as JSON.
    fleet: watch::Receiver<Arc<String>>,
    /// One permit per open event stream.
    streams: Arc<Semaphore>,
    /// Ends every event stream when the page stops.
    shutdown: CancellationToken,
}

/// Serves until `shutdown`.
pub async fn serve(
    listener: tokio::net::TcpListener,
    fleet: watch::Receiver<Arc<String>>,
    shutdown: CancellationToken,
) -> std::io::Result<()> {
    let page = Page {
        fleet,
        streams: Arc::new(Semaphore::new(MAX_EVENT_STREAMS)),
        shutdown: shutdown.clone(),
    };
    let app = Router::new()
        .route(
            "/",
            get(|| async { file(INDEX_HTML, "text/html; charset=utf-8") }),
        )
        .route(
            "/app.js",
            get(|| async { file(APP_JS, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/style.css",
            get(|| async { file(STYLE_CSS, "text/css; charset=utf-8") }),
        )
        .route("/api/fleet", get(current))
        .route("/events", get(events))
        .with_state(page);
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown.cancelled_owned())
        .await
}

/// A file of the page, with headers that keep it to itself: its own
/// origin only, no framing, no guessing of types.
fn file(body: &'static str, content_type: &'static str) -> Response {
    let mut response = body.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static("default-src 'self'; frame-ancestors 'none'"),
    );
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}

async fn current(State(page): State<Page>) -> Response {
    let json = page.fleet.borrow().clone();
    let mut response = json.as_str().to_owned().into_response();
    response.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    response
}

async fn events(State(page): State<Page>) -> Response {
    let Ok(permit) = page.streams.clone().try_acquire_owned() else {
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            format!("{MAX_EVENT_STREAMS} pages are open already; close one and reload"),
        )
            .into_response();
    };
    let stream = futures_util::stream::unfold(
        Stream {
            fleet: page.fleet,
            shutdown: page.shutdown,
            first: true,
            _permit: permit,
        },
        next_event,
    );
    Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(KEEP_ALIVE))
        .into_response()
}

/// One page's event stream: the current view first, then each new one.
struct Stream {
    fleet: watch::Receiver<Arc<String>>,
    shutdown: CancellationToken,
    first: bool,
    /// Held while the stream is open.
    _permit: OwnedSemaphorePermit,
}

async fn next_event(mut stream: Stream) -> Option<(Result<Event, Infallible>, Stream)> {
    if !stream.first {
        tokio::select! {
            changed = stream.fleet.changed() => changed.ok()?,
            _ = stream.shutdown.cancelled() => return None,
        }
    }
    stream.first = false;
    let json = stream.fleet.borrow_and_update().clone();
    Some((
        Ok(Event::default().event("fleet").data(json.as_str())),
        stream,
    ))
}
