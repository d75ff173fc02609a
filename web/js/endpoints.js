// Every backend path the dashboard uses, in one place, so that following a backend's API is one edit.
// Paths are relative to the service: call("rig", RIG.status) goes to /api/rig/v1/status.

export const RIG = {
  status: "/v1/status",
  servos: "/v1/servos",
  jog: "/v1/jog",                    // POST {pose: {axis: degrees}, relative}
  home: "/v1/home",                  // POST
  estop: "/v1/estop",                // POST
  reboot: "/v1/reboot",              // POST {axes: [axis]}
  rig: "/v1/rig",                    // rig configuration (axes with soft limits), estop, active session
  plans: "/v1/plans",                // GET: built-in plans, {name: description}
  estimate: "/v1/plans/estimate",    // POST {plan} -> PlanEstimate {frames, total_s, ...}; token (inline plans)
  planEstimate: (name) => `/v1/plans/${encodeURIComponent(name)}/estimate`, // GET, built-in plan, no token
  scenes: "/v1/scenes",              // GET: built-in scenes (sim mode)
  sessions: "/v1/sessions",          // GET list, POST {name, plan}
  events: "/v1/events",              // SSE: progress | state | servos | fault | estop
  session: (id) => `/v1/sessions/${encodeURIComponent(id)}`,
  sessionAction: (id, a) => `/v1/sessions/${encodeURIComponent(id)}/${a}`, // pause|resume|abort
  frame: (id, i) => `/v1/sessions/${encodeURIComponent(id)}/frames/${i}/image`,
  thumbnail: (id, i) => `/v1/sessions/${encodeURIComponent(id)}/frames/${i}/thumbnail`,
};

export const JOBS = {
  jobs: "/v1/jobs",                  // GET list, POST {capture, object, ...}
  job: (id) => `/v1/jobs/${encodeURIComponent(id)}`,
  action: (id, a) => `/v1/jobs/${encodeURIComponent(id)}/${a}`, // cancel|retry
  events: (id) => `/v1/jobs/${encodeURIComponent(id)}/events`,
  report: (id) => `/v1/jobs/${encodeURIComponent(id)}/report`,
};

export const RENDER = {
  objects: "/v1/objects",
  object: (id) => `/v1/objects/${encodeURIComponent(id)}`,
  renders: (id) => `/v1/objects/${encodeURIComponent(id)}/renders`, // POST RenderRequest; ?alpha=true: RGBA PNG
};

// The gateway's own endpoints (not proxied).
export const GATEWAY = {
  truth: "/api/truth",               // POST {scene, request}; ?alpha=true: RGBA PNG (alpha = object)
};

// Response header of a render: angles from the request's camera and lamps to the captured directions.
export const COVERAGE_HEADER = "X-Lightdome-Coverage";

export const api = (service, path) => `/api/${service}${path}`;
