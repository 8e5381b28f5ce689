// The controller's elements on the page: the same forms as qftsynth/shape/elements.py
// (each element of unit DC gain; in z by the matched map z = e^{sT}), their
// frequency responses, and the element solved from a drag of a loop point.
"use strict";

const QE = (() => {
  const PARAMS = {
    gain: ["k"], real_zero: ["omega"], real_pole: ["omega"],
    complex_zero: ["zeta", "omega"], complex_pole: ["zeta", "omega"],
    lead_lag: ["phase_deg", "omega"], notch: ["omega", "zeta_zero", "zeta_pole"],
    integrator: ["order"], differentiator: ["order"], z_zero: ["z"], z_pole: ["z"],
  };
  const LABEL = {
    gain: "gain", real_zero: "real zero", real_pole: "real pole",
    complex_zero: "complex zeros", complex_pole: "complex poles", lead_lag: "lead/lag",
    notch: "notch", integrator: "integrator", differentiator: "differentiator",
    z_zero: "z-plane zero", z_pole: "z-plane pole",
  };

  function pair(zeta, w) {
    const re = -zeta * w, im = w * Math.sqrt(1 - zeta * zeta);
    return [[re, im], [re, -im]];
  }

  // s-plane roots (z-plane for z_zero / z_pole): {zeros: [[re, im]], poles: [...]}
  function roots(el) {
    const k = el.kind;
    if (k === "gain") return { zeros: [], poles: [] };
    if (k === "real_zero") return { zeros: [[-el.omega, 0]], poles: [] };
    if (k === "real_pole") return { zeros: [], poles: [[-el.omega, 0]] };
    if (k === "complex_zero") return { zeros: pair(el.zeta, el.omega), poles: [] };
    if (k === "complex_pole") return { zeros: [], poles: pair(el.zeta, el.omega) };
    if (k === "lead_lag") {
      const s = Math.sin(el.phase_deg * Math.PI / 180), a = (1 + s) / (1 - s);
      return { zeros: [[-el.omega / Math.sqrt(a), 0]], poles: [[-el.omega * Math.sqrt(a), 0]] };
    }
    if (k === "notch") return { zeros: pair(el.zeta_zero, el.omega), poles: pair(el.zeta_pole, el.omega) };
    const n = Math.round(el.order || 0), zs = [];
    for (let i = 0; i < n; i++) zs.push([0, 0]);
    if (k === "integrator") return { zeros: [], poles: zs };
    if (k === "differentiator") return { zeros: zs, poles: [] };
    if (k === "z_zero") return { zeros: [[el.z, 0]], poles: [] };
    return { zeros: [], poles: [[el.z, 0]] };
  }

  // complex helpers on [re, im]
  const mul = (a, b) => [a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0]];
  const div = (a, b) => { const d = b[0] * b[0] + b[1] * b[1]; return [(a[0] * b[0] + a[1] * b[1]) / d, (a[1] * b[0] - a[0] * b[1]) / d]; };
  const cexp = (a) => { const m = Math.exp(a[0]); return [m * Math.cos(a[1]), m * Math.sin(a[1])]; };
  const abs = (a) => Math.hypot(a[0], a[1]);

  // the zpk of an element list, as elements_to_zpk in Python: {gain, zeros, poles}
  function toZpk(els, T) {
    let gain = [1, 0];
    const zeros = [], poles = [];
    for (const el of els) {
      if (el.kind === "gain") { gain = mul(gain, [el.k, 0]); continue; }
      const zp = el.kind === "z_zero" || el.kind === "z_pole";
      const r = roots(el);
      for (const [list, sign, out] of [[r.zeros, 1, zeros], [r.poles, -1, poles]]) {
        for (let root of list) {
          if (T != null && !zp) root = (root[0] === 0 && root[1] === 0) ? [1, 0] : cexp([root[0] * T, root[1] * T]);
          const atDc = T == null ? abs(root) <= 1e-9 : abs([root[0] - 1, root[1]]) <= 1e-9 * Math.max(1, abs(root));
          if (atDc) { if (T != null) gain = mul(gain, [Math.pow(T, -sign), 0]); }
          else {
            const dc = T == null ? [-root[0], -root[1]] : [1 - root[0], -root[1]];
            gain = sign > 0 ? div(gain, dc) : mul(gain, dc);
          }
          out.push(root);
        }
      }
    }
    return { gain: gain[0], zeros, poles };
  }

  // response of a zpk on the grid omega [rad/s]: {re: Float64Array, im: Float64Array}
  function response(zpk, omega, T) {
    const n = omega.length, re = new Float64Array(n), im = new Float64Array(n);
    for (let i = 0; i < n; i++) {
      const s = T == null ? [0, omega[i]] : [Math.cos(omega[i] * T), Math.sin(omega[i] * T)];
      let v = [zpk.gain, 0];
      for (const z of zpk.zeros) v = mul(v, [s[0] - z[0], s[1] - z[1]]);
      for (const p of zpk.poles) v = div(v, [s[0] - p[0], s[1] - p[1]]);
      re[i] = v[0]; im[i] = v[1];
    }
    return { re, im };
  }

  function elementAt(el, w, T) {
    const r = response(toZpk([el], T), [w], T);
    return [r.re[0], r.im[0]];
  }

  // Solve ``kind`` from the wanted factor c (complex, the target loop value over the
  // loop value now) at w: the element's parameters, and the gain factor that the
  // gain element takes (1 when the element meets c alone), or null when no element
  // of the kind gives that move. Closed forms of the continuous elements (a sampled
  // problem's elements then differ from them towards the Nyquist frequency).
  function solve(kind, c, w, old, dphDeg) {
    const m = abs(c), ph = Math.atan2(c[1], c[0]);
    const deg = ph * 180 / Math.PI;
    if (kind === "gain") return { el: { kind: "gain", k: (old ? old.k : 1) * m }, gain: 1 };
    if (kind === "real_zero" || kind === "real_pole") {
      const target = old ? mul(c, elementAt(old, w, null)) : c;
      const phi = Math.atan2(target[1], target[0]) * (kind === "real_zero" ? 1 : -1);
      if (!(phi > 1e-3 && phi < Math.PI / 2 - 1e-3)) return null;
      const el = { kind, omega: w / Math.tan(phi) };
      const got = elementAt(el, w, null);
      return { el, gain: abs(target) / abs(got) };
    }
    if (kind === "lead_lag") {
      const target = old ? mul(c, elementAt(old, w, null)) : c;
      // (1 + j a) = target (1 + j b): a = w/wz, b = w/wp
      const cr = target[0], ci = target[1];
      if (Math.abs(ci) > 1e-9) {
        const b = (cr - 1) / ci, a = ci + b * cr;
        if (a > 0 && b > 0) {
          const alpha = a / b, wz = w / a, wp = w / b;
          const phase = Math.asin((alpha - 1) / (alpha + 1)) * 180 / Math.PI;
          if (Math.abs(phase) > 0.05 && Math.abs(phase) < 89) {
            return { el: { kind, phase_deg: phase, omega: Math.sqrt(wz * wp) }, gain: 1 };
          }
        }
      }
      const tdeg = Math.atan2(ci, cr) * 180 / Math.PI;
      if (!(Math.abs(tdeg) > 0.05 && Math.abs(tdeg) < 85)) return null;
      const el = { kind, phase_deg: tdeg, omega: w };
      return { el, gain: abs(target) / abs(elementAt(el, w, null)) };
    }
    if (kind === "complex_pole" || kind === "complex_zero") {
      let target = old ? mul(c, elementAt(old, w, null)) : c;
      if (kind === "complex_pole") target = div([1, 0], target);
      // 1 - x^2 + j 2 zeta x = target, x = w / wn
      const x2 = 1 - target[0];
      if (x2 > 1e-9) {
        const x = Math.sqrt(x2), zeta = target[1] / (2 * x);
        if (zeta > 0.005 && zeta < 0.995) return { el: { kind, zeta, omega: w / x }, gain: 1 };
      }
      // no pair meets the move alone: keep ζ, solve ωn from the phase, the gain the rest
      const zeta = old ? old.zeta : 0.5, th = Math.atan2(target[1], target[0]);
      if (!(th > 1e-3 && th < Math.PI - 1e-3)) return null;
      const t = Math.tan(th);
      const x = Math.abs(t) < 1e-12 ? 1 : (-zeta + Math.sign(t) * Math.sqrt(zeta * zeta + t * t)) / t;
      if (!(x > 0)) return null;
      const el = { kind, zeta, omega: w / x };
      const want = old ? mul(c, elementAt(old, w, null)) : c;
      return { el, gain: abs(want) / abs(elementAt(el, w, null)) };
    }
    if (kind === "notch") {
      // (1 − x² + 2jζz·x) = t·(1 − x² + 2jζp·x), x = w/ωn: ζp kept (the element's, else
      // 0.5, else the first of a few that reaches), ωn and ζz solved so that the notch
      // alone is the move
      const t = old ? mul(c, elementAt(old, w, null)) : c;
      if (Math.abs(1 - t[0]) < 1e-12) return null;
      for (const zp of [old ? old.zeta_pole : 0.5, 0.5, 0.7, 0.3, 0.9, 0.2, 0.1]) {
        const r = -t[1] * zp / (1 - t[0]), x = -r + Math.sqrt(r * r + 1), zz = t[1] * r + t[0] * zp;
        if (x > 0 && zz > 1e-4 && zz < 0.995) return { el: { kind, omega: w / x, zeta_zero: zz, zeta_pole: zp }, gain: 1 };
      }
      return null;
    }
    if (kind === "integrator" || kind === "differentiator") return solveOrder(kind, c, w, old, null, dphDeg);
    void deg;
    return null;
  }

  // An integrator or differentiator: its order from the phase of the move (unwrapped,
  // ``dphDeg``, so that 3 or 4 of them can be asked for), the gain the magnitude; in z
  // (T/(z − 1) per order) from that element's own phase and magnitude at z = e^{jwT}
  function solveOrder(kind, c, w, old, T, dphDeg) {
    const one = elementAt({ kind, order: 1 }, w, T);
    let step = Math.atan2(one[1], one[0]) * 180 / Math.PI;  // one order's phase
    if (kind === "integrator" && step > 0) step -= 360;
    if (kind === "differentiator" && step < 0) step += 360;
    const dph = dphDeg === undefined || dphDeg === null ? Math.atan2(c[1], c[0]) * 180 / Math.PI : dphDeg;
    const want = dph + (old ? old.order * step : 0);
    const n = Math.round(want / step);
    if (!(n >= 1 && n <= 4)) return null;
    const el = { kind, order: n };
    const mag = abs(c) * (old ? abs(elementAt(old, w, T)) : 1);
    return { el, gain: mag / abs(elementAt(el, w, T)) };
  }

  // A sampled problem's elements are in z (the matched map): refine the continuous
  // closed form of ``solve`` by Newton steps on the element's own response at
  // z = e^{jwT}, so that the dragged point lands on the pointer there too. The
  // parameters solved (ω in log) are the element's two when it meets the move alone,
  // else the one that sets its phase (the gain takes the magnitude).
  function solveT(kind, c, w, old, T, dphDeg) {
    if (kind === "integrator" || kind === "differentiator") return solveOrder(kind, c, w, old, T, dphDeg);
    const sol = solve(kind, c, w, old, dphDeg);
    if (T == null || !sol || kind === "gain") return sol;
    const exact = sol.gain === 1;
    const two = kind === "lead_lag" ? ["phase_deg", "omega"] : kind === "notch" ? ["zeta_zero", "omega"] : ["zeta", "omega"];
    const one = kind === "real_zero" || kind === "real_pole" ? ["omega"]
      : kind === "lead_lag" ? ["phase_deg"] : ["omega"];
    if (exact && !(kind === "real_zero" || kind === "real_pole")) {
      const got = refine(sol, two, c, w, old, T);
      if (got) return got;
    }
    return refine(sol, one, c, w, old, T);
  }

  // Newton steps from ``sol`` on ``names``; null when they do not reach the move (an
  // element in z cannot make every move its continuous form makes: a real zero's
  // phase at ω is at least ωT, that of z, when it sits at z = 0)
  function refine(sol, names, c, w, old, T) {
    const target = old ? mul(c, elementAt(old, w, T)) : c;
    const toX = (el) => names.map((n) => (n === "omega" ? Math.log(el.omega) : el[n]));
    const fromX = (x) => { const el = Object.assign({}, sol.el); names.forEach((n, i) => { el[n] = n === "omega" ? Math.exp(x[i]) : x[i]; }); return el; };
    const resid = (x) => {
      const r = div(elementAt(fromX(x), w, T), target);
      const out = [Math.atan2(r[1], r[0])];
      if (names.length === 2) out.unshift(Math.log(abs(r)));
      return out;
    };
    const ok = (el) => (el.zeta === undefined || (el.zeta > 0.005 && el.zeta < 0.995)) &&
      (el.zeta_zero === undefined || (el.zeta_zero > 1e-4 && el.zeta_zero < 0.995)) &&
      (el.phase_deg === undefined || (Math.abs(el.phase_deg) > 0.05 && Math.abs(el.phase_deg) < 89)) && el.omega > 0 && el.omega * T < Math.PI;
    let x = toX(sol.el), done = false;
    for (let it = 0; it < 30; it++) {
      const r = resid(x);
      if (Math.hypot(...r) < 1e-9) { done = true; break; }
      const h = 1e-6, J = names.map((_, j) => { const xp = x.slice(); xp[j] += h; const rp = resid(xp); return rp.map((v, i) => (v - r[i]) / h); });
      let dx;
      if (names.length === 1) dx = [-r[0] / J[0][0]];
      else {
        // J[j][i] = d r_i / d x_j
        const a = J[0][0], b = J[1][0], cc = J[0][1], d = J[1][1], det = a * d - b * cc;
        if (!isFinite(det) || Math.abs(det) < 1e-14) break;
        dx = [-(d * r[0] - b * r[1]) / det, -(-cc * r[0] + a * r[1]) / det];
      }
      if (!dx.every(isFinite)) break;
      const step = Math.min(1, 0.5 / Math.max(...dx.map(Math.abs)));
      x = x.map((v, i) => v + step * dx[i]);
    }
    const el = fromX(x);
    if (!(done || Math.hypot(...resid(x)) < 1e-6) || !ok(el)) return null;
    return { el, gain: names.length === 2 ? 1 : abs(target) / abs(elementAt(el, w, T)) };
  }

  function defaults(kind, wMid, T) {
    switch (kind) {
      case "gain": return { kind, k: 1 };
      case "real_zero": case "real_pole": return { kind, omega: wMid };
      case "complex_zero": case "complex_pole": return { kind, zeta: 0.5, omega: wMid };
      case "lead_lag": return { kind, phase_deg: 30, omega: wMid };
      case "notch": return { kind, omega: wMid, zeta_zero: 0.05, zeta_pole: 0.5 };
      case "integrator": case "differentiator": return { kind, order: 1 };
      default: return { kind, z: T != null ? -0.5 : 0 };
    }
  }

  return { PARAMS, LABEL, toZpk, response, elementAt, solve, solveT, defaults, mul, div, abs };
})();
