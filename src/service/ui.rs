//! The live view at `/ui`: one page, a script and a style sheet, embedded in
//! the binary so that it works on a robot network without internet. The
//! page holds no data; it reads the sessions, the event streams and the
//! latest images through the API with the viewer's credentials.

use axum::http::header;
use axum::response::IntoResponse;

const INDEX: &str = include_str!("ui/index.html");
const SCRIPT: &str = include_str!("ui/app.js");
const STYLE: &str = include_str!("ui/app.css");

fn asset(content_type: &'static str, body: &'static str) -> axum::response::Response {
    // Assets change with the binary only; a short cache keeps a page that
    // is left open from fetching them on every reload after an upgrade.
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "max-age=60")], body).into_response()
}

pub fn router<S: Clone + Send + Sync + 'static>() -> axum::Router<S> {
    axum::Router::new().route("/ui", axum::routing::get(|| async { asset("text/html; charset=utf-8", INDEX) })).route(
        "/ui/{asset}",
        axum::routing::get(|axum::extract::Path(name): axum::extract::Path<String>| async move {
            match name.as_str() {
                "app.js" => asset("text/javascript; charset=utf-8", SCRIPT),
                "app.css" => asset("text/css; charset=utf-8", STYLE),
                "" | "index.html" => asset("text/html; charset=utf-8", INDEX),
                other => super::wire::errors::ApiError::from(crate::Error::NotFound(format!(
                    "no asset /ui/{}; the page is at /ui",
                    crate::error::echo(other)
                )))
                .into_response(),
            }
        }),
    )
}
