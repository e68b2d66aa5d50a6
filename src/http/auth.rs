//! Bearer tokens: who may do what.
//!
//! | access    | routes                                         | token needed (when any is configured) |
//! |-----------|------------------------------------------------|---------------------------------------|
//! | `Public`  | /healthz, /readyz, /metrics, /openapi.yaml, /docs, /viewer | none                      |
//! | `Read`    | every GET under /v1                            | client or admin                       |
//! | `Localize`| POST /v1/projects/{project}/localize           | client or admin                       |
//! | `Admin`   | every other write                              | admin                                 |
//!
//! With no token configured everything is open, and the service refuses to bind anything but
//! loopback unless `--insecure-open`. Tokens are compared in constant time (as SHA-256 digests,
//! so that their lengths do not leak either).

use std::path::Path;

use anyhow::{Context, bail};
use axum::extract::Request;
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use super::error::ApiError;
use crate::config::Config;

/// What a token may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Read and localize.
    Client,
    /// Everything.
    Admin,
}

/// What a route needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// No token, ever.
    Public,
    /// A client or admin token.
    Read,
    /// A client or admin token (localize writes history but is what clients are for).
    Localize,
    /// An admin token.
    Admin,
}

/// Who made the request, as the auth layer found it (a request extension). `None` when the
/// service runs open.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Caller(pub Option<Role>);

/// The configured tokens, as SHA-256 digests.
#[derive(Debug, Default)]
pub struct Tokens {
    entries: Vec<(Role, [u8; 32])>,
}

fn digest(token: &str) -> [u8; 32] {
    Sha256::digest(token.as_bytes()).into()
}

impl Tokens {
    /// Tokens from `--admin-token`, `--client-token` and `--tokens-file`.
    pub fn from_config(config: &Config) -> anyhow::Result<Tokens> {
        let mut tokens = Tokens::default();
        if let Some(t) = &config.admin_token {
            tokens.add(Role::Admin, t).context("--admin-token")?;
        }
        if let Some(t) = &config.client_token {
            tokens.add(Role::Client, t).context("--client-token")?;
        }
        if let Some(path) = &config.tokens_file {
            tokens.read_file(path)?;
        }
        Ok(tokens)
    }

    fn add(&mut self, role: Role, token: &str) -> anyhow::Result<()> {
        let token = token.trim();
        if token.is_empty() {
            bail!("a token may not be empty");
        }
        self.entries.push((role, digest(token)));
        Ok(())
    }

    fn read_file(&mut self, path: &Path) -> anyhow::Result<()> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading tokens file {}", path.display()))?;
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let where_ = || format!("{}:{}", path.display(), i + 1);
            let (role, token) = line.split_once(':').with_context(|| {
                format!("{}: expected `admin:TOKEN` or `client:TOKEN`", where_())
            })?;
            let role = match role.trim() {
                "admin" => Role::Admin,
                "client" => Role::Client,
                other => bail!("{}: unknown role {other:?} (admin or client)", where_()),
            };
            self.add(role, token).with_context(where_)?;
        }
        Ok(())
    }

    /// Whether no token is configured (the service runs open).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The role of a presented token. Compares with every configured token in constant time.
    pub fn role_of(&self, presented: &str) -> Option<Role> {
        let presented = digest(presented);
        let mut found = None;
        for (role, known) in &self.entries {
            if bool::from(known.ct_eq(&presented)) {
                // Admin wins when a token is listed under both roles.
                found = match (found, role) {
                    (Some(Role::Admin), _) => Some(Role::Admin),
                    _ => Some(*role),
                };
            }
        }
        found
    }

    /// Decides a request: the caller's role, or the error to answer.
    pub fn check(&self, access: Access, authorization: Option<&str>) -> Result<Caller, ApiError> {
        if access == Access::Public || self.is_empty() {
            return Ok(Caller(None));
        }
        let token = authorization
            .and_then(|v| {
                v.strip_prefix("Bearer ")
                    .or_else(|| v.strip_prefix("bearer "))
            })
            .map(str::trim)
            .ok_or(ApiError::Unauthorized)?;
        let role = self.role_of(token).ok_or(ApiError::Unauthorized)?;
        match (access, role) {
            (Access::Admin, Role::Client) => Err(ApiError::Forbidden("this needs an admin token")),
            _ => Ok(Caller(Some(role))),
        }
    }
}

/// The auth layer of one route (see [`super::routes`]).
pub(crate) async fn authorize(
    tokens: std::sync::Arc<Tokens>,
    access: Access,
    mut req: Request,
    next: Next,
) -> Response {
    let authorization = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    match tokens.check(access, authorization) {
        Ok(caller) => {
            req.extensions_mut().insert(caller);
            next.run(req).await
        }
        Err(err) => {
            // Read (a bounded part of) the body before answering, so that a client still
            // sending it reads the answer instead of a connection reset.
            let body = req.into_body();
            let _ = tokio::time::timeout(
                std::time::Duration::from_secs(5),
                axum::body::to_bytes(body, DRAIN_BYTES),
            )
            .await;
            err.into_response()
        }
    }
}

/// How much of a refused request's body is read before answering.
const DRAIN_BYTES: usize = 4 << 20;

#[cfg(test)]
mod tests {
    use super::*;

    fn tokens() -> Tokens {
        let mut t = Tokens::default();
        t.add(Role::Admin, "adm").unwrap();
        t.add(Role::Client, "cli").unwrap();
        t
    }

    #[test]
    fn rules() {
        let t = tokens();
        let code = |a, h| t.check(a, h).map_err(|e: ApiError| e.code());
        assert_eq!(code(Access::Public, None), Ok(Caller(None)));
        assert_eq!(code(Access::Read, None), Err("unauthorized"));
        assert_eq!(code(Access::Read, Some("Bearer nope")), Err("unauthorized"));
        assert_eq!(code(Access::Read, Some("Basic cli")), Err("unauthorized"));
        assert_eq!(
            code(Access::Read, Some("Bearer cli")),
            Ok(Caller(Some(Role::Client)))
        );
        assert_eq!(
            code(Access::Localize, Some("Bearer cli")),
            Ok(Caller(Some(Role::Client)))
        );
        assert_eq!(code(Access::Admin, Some("Bearer cli")), Err("forbidden"));
        assert_eq!(
            code(Access::Admin, Some("Bearer adm")),
            Ok(Caller(Some(Role::Admin)))
        );
        assert_eq!(
            Tokens::default().check(Access::Admin, None).unwrap(),
            Caller(None)
        );
    }

    #[test]
    fn tokens_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokens");
        std::fs::write(&path, "# comment\nadmin: a1\n\nclient:c1\n").unwrap();
        let mut t = Tokens::default();
        t.read_file(&path).unwrap();
        assert_eq!(t.role_of("a1"), Some(Role::Admin));
        assert_eq!(t.role_of("c1"), Some(Role::Client));
        std::fs::write(&path, "root:x\n").unwrap();
        let err = Tokens::default().read_file(&path).unwrap_err();
        assert!(format!("{err:#}").contains(":1"), "{err:#}");
    }
}
