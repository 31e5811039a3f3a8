// The station's REST API (service-contract.md + ARCHITECTURE.md): fetch with errors
// turned into words. Every failure is an ApiError whose message a technician can read.

const TOKEN_KEY = "station.api_token";

/** An HTTP failure: `status` 0 means the station could not be reached. */
export class ApiError extends Error {
  constructor(message, { status = 0, field = null, path = "" } = {}) {
    super(message);
    this.name = "ApiError";
    this.status = status;
    this.field = field;
    this.path = path;
  }
}

export function token() {
  try {
    return sessionStorage.getItem(TOKEN_KEY) || "";
  } catch {
    return "";
  }
}

export function setToken(t) {
  try {
    if (t) sessionStorage.setItem(TOKEN_KEY, t);
    else sessionStorage.removeItem(TOKEN_KEY);
  } catch {
    /* storage unavailable: the token lasts for this request only */
  }
}

/** Called on a 401 to ask for a token; resolves to the new token or "" (set by app.js). */
let askToken = async () => "";
export function onTokenNeeded(fn) {
  askToken = fn;
}

async function errorFromResponse(res, method, path) {
  let message = "";
  let field = null;
  const text = await res.text().catch(() => "");
  try {
    const body = JSON.parse(text);
    if (body && typeof body.error === "string") {
      message = body.error;
      field = body.field ?? null;
    }
  } catch {
    // Plain-text bodies are shown; HTML error pages (a proxy, a wrong server) are not.
    const t = text.trim();
    if (t && !t.startsWith("<")) message = t.slice(0, 300);
  }
  const what = `${method} ${path}`;
  const status = `${res.status} ${res.statusText || ""}`.trim();
  return new ApiError(message ? `${message} (${what}: ${status})` : `${what} failed: ${status}`, {
    status: res.status,
    field,
    path,
  });
}

/**
 * Calls the API. `body` (an object) is sent as JSON. Resolves to the parsed JSON body
 * (or the text for non-JSON replies); rejects with an ApiError.
 */
export async function api(path, { method = "GET", body, signal, retryAuth = true } = {}) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const t = token();
  // Every request carries the token the technician gave: mutating ones need it, and
  // with --read-token so does every read.
  if (t) headers.Authorization = `Bearer ${t}`;
  let res;
  try {
    res = await fetch(path, {
      method,
      headers,
      body: body === undefined ? undefined : JSON.stringify(body),
      signal,
      cache: "no-store",
    });
  } catch (e) {
    if (e && e.name === "AbortError") throw e;
    throw new ApiError(`Cannot reach the station (${method} ${path}): ${e && e.message ? e.message : e}`, {
      path,
    });
  }
  if (res.status === 401 && retryAuth) {
    const fresh = await askToken();
    if (fresh) {
      setToken(fresh);
      return api(path, { method, body, signal, retryAuth: false });
    }
  }
  if (!res.ok) throw await errorFromResponse(res, method, path);
  const type = res.headers.get("content-type") || "";
  if (type.includes("json")) {
    try {
      return await res.json();
    } catch (e) {
      throw new ApiError(`The station sent malformed JSON for ${method} ${path}: ${e.message}`, {
        status: res.status,
        path,
      });
    }
  }
  return res.text();
}

export const get = (path, opts) => api(path, { ...opts, method: "GET" });
export const post = (path, body, opts) => api(path, { ...opts, method: "POST", body });
