// Every backend path the dashboard uses, in one place, so that following a backend's API is one edit.
// Paths are relative to the service: call("rig", RIG.status) goes to /api/rig/v1/status.
//
// Each entry's comment starts with the HTTP method(s) the pages use; a parameter with a fixed set of
// values says so ("a: pause|resume|abort"). tests/web/test_endpoints.py reads this file and checks every
// path and method against the real services' OpenAPI (rig, job API, render service, simulated dome, gateway).

export const RIG = {
  status: "/v1/status",              // GET ?since=&wait=: StatusResponse
  servos: "/v1/servos",              // GET: [ServoInfo]
  jog: "/v1/jog",                    // POST {pose: {axis: degrees}, relative} -> {measured}
  home: "/v1/home",                  // POST -> {measured}
  estop: "/v1/estop",                // POST: torque off, latched (rig state "estopped") until torque on
  torque: "/v1/torque",              // POST {on}: on clears an emergency stop
  reboot: "/v1/reboot",              // POST {axes: [axis]}
  rig: "/v1/rig",                    // GET: rig configuration (axes, home, time_scale), state, estop, active session
  timeScale: "/v1/rig/time_scale",   // PUT {time_scale} -> RigInfo (token); sim only, 409 while a session is active
  plans: "/v1/plans",                // GET: built-in plans, {name: description}
  estimate: "/v1/plans/estimate",    // POST {plan} -> PlanEstimate {frames, total_s, ...}; token (inline plans)
  planEstimate: (name) => `/v1/plans/${encodeURIComponent(name)}/estimate`, // GET, built-in plan, no token
  sessions: "/v1/sessions",          // GET list, POST {name, plan}
  events: "/v1/events",              // GET (SSE): progress | state | servos | fault | estop
  session: (id) => `/v1/sessions/${encodeURIComponent(id)}`, // GET: SessionInfo
  sessionAction: (id, a) => `/v1/sessions/${encodeURIComponent(id)}/${a}`, // POST; a: pause|resume|abort
  frame: (id, i) => `/v1/sessions/${encodeURIComponent(id)}/frames/${i}/image`, // GET: PNG
  thumbnail: (id, i) => `/v1/sessions/${encodeURIComponent(id)}/frames/${i}/thumbnail`, // GET: PNG
};

export const JOBS = {
  jobs: "/v1/jobs",                  // GET list (jobs are submitted through GATEWAY.process)
  job: (id) => `/v1/jobs/${encodeURIComponent(id)}`, // GET: JobStatus
  action: (id, a) => `/v1/jobs/${encodeURIComponent(id)}/${a}`, // POST; a: cancel|retry
  events: (id) => `/v1/jobs/${encodeURIComponent(id)}/events`, // GET (SSE)
};

export const RENDER = {
  objects: "/v1/objects",            // GET: {objects: [...]}
  object: (id) => `/v1/objects/${encodeURIComponent(id)}`, // GET, DELETE (token): ObjectDetail with the quality report; DELETE removes the store
  exportZip: (id) => `/v1/objects/${encodeURIComponent(id)}/export`, // GET: the store as a zip (a download link)
  rename: (id) => `/v1/objects/${encodeURIComponent(id)}/rename`, // POST {name} (token): never replaces
  renders: (id) => `/v1/objects/${encodeURIComponent(id)}/renders`, // POST RenderRequest; ?alpha=true: RGBA PNG
  quality: (id) => `/v1/objects/${encodeURIComponent(id)}/quality`, // GET: data of the quality pictures (QualityPictures)
};

// The simulated dome (proxied in simulated mode only; the gateway answers 404 on hardware).
export const DOME = {
  truth: "/v1/truth",                // POST {scene, request} (token): ground truth PNG; ?alpha=true: RGBA (alpha = object)
};

// The gateway's own endpoints (not proxied): call("", GATEWAY.config).
export const GATEWAY = {
  health: "/healthz",                // GET: every backend's state
  config: "/api/config",             // GET: mode, scene, token_required, backends
  authCheck: "/api/auth/check",      // GET with the bearer token: 200 or 401
  process: "/api/process",           // POST {session, object?, params?}: a job for a finished session
};

// Response header of a render: angles from the request's camera and lamps to the captured directions.
export const COVERAGE_HEADER = "X-Lightdome-Coverage";

export const api = (service, path) => `/api/${service}${path}`;
