// Talking to the labeling service: bearer token, JSON bodies, errors as exceptions that say
// whether trying again later can help (NetworkError, or ApiError with `transient`).

export class NetworkError extends Error {
  constructor(cause) {
    super("The service cannot be reached.");
    this.cause = cause;
  }
}

export class ApiError extends Error {
  constructor(status, detail) {
    super(detail || `The service answered ${status}.`);
    this.status = status;
  }

  /** 5xx, timeouts and rate limits pass; other 4xx answers will not change on a retry. */
  get transient() {
    return this.status >= 500 || this.status === 408 || this.status === 429;
  }
}

/** A token kept for this browser tab only (sessionStorage), under `key`. */
export function tokenStore(key) {
  return {
    get: () => sessionStorage.getItem(key),
    set: (token) => sessionStorage.setItem(key, token),
    clear: () => sessionStorage.removeItem(key),
  };
}

/** `request(method, path, body)` resolves to `{status, data, response}`; raises the errors above. */
export function client(getToken) {
  async function send(method, path, body, { raw = false } = {}) {
    const headers = { Accept: raw ? "*/*" : "application/json" };
    const token = getToken();
    if (token) headers.Authorization = `Bearer ${token}`;
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let response;
    try {
      response = await fetch(path, {
        method,
        headers,
        body: body === undefined ? undefined : JSON.stringify(body),
        cache: "no-store",
      });
    } catch (err) {
      throw new NetworkError(err);
    }
    if (!response.ok) {
      let detail = "";
      try {
        detail = (await response.json()).detail;
      } catch {
        // not JSON (a proxy's error page): keep the status line only
      }
      throw new ApiError(response.status, typeof detail === "string" ? detail : "");
    }
    if (raw) return { status: response.status, response };
    const data = response.status === 204 ? null : await response.json();
    return { status: response.status, data, response };
  }
  return {
    get: (path, opts) => send("GET", path, undefined, opts),
    post: (path, body) => send("POST", path, body ?? {}),
    patch: (path, body) => send("PATCH", path, body),
  };
}

/** A submission id the service accepts ([A-Za-z0-9_.:-], at most 64): 128 random bits. */
export function submissionId() {
  const bytes = crypto.getRandomValues(new Uint8Array(16));
  return "s-" + Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

export const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
