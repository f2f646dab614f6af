"""The numba kernels of the compiled engine (``sim_plant.fast``, ``--engine numba``).

Imported only when that backend runs, so that the numpy path and the C engine never import
numba. ``sim_plant.fast`` prepares the arrays and calls ``_block`` one block of samples at a
time; ``sim_plant/cengine.c`` is the same code in C. What each kernel mirrors:

- ``_axis`` = ``iblf.axis_terms`` on floats (``_pieces``, ``_T``, ``_rho_bar_partials_from``);
- ``_step`` = ``IblfController.step`` for one robot, including the barrier-first allocation,
  the brakes and the push-back of ``saturation``;
- ``_accel`` / the RK4 loop = ``RRPDynamics._accel`` and ``integrator.rk4_hold``.
"""

import math

import numpy as np
from numba import njit, prange

__all__ = ['_block']

_jit = njit(cache=True, fastmath=False, nogil=True)


@_jit
def _sign(v):
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


@_jit
def _f(u, kc):
    au = abs(u)
    return _sign(u) * 0.5 * math.log1p(2.0 * au / (kc - au))


@_jit
def _axis(x, dx, xd, dxd, ddxd, kc, kz):
    """iblf.axis_terms on floats: (alpha (13), alpha_dot, phi (18))."""
    z = x - xd
    kz_ = kc * abs(z)
    if z >= 0.0:
        D = (kc - x) * (kc + xd) + kz_
    else:
        D = (kc - xd) * (kc + x) + kz_
    w = z * kc / D
    if abs(w) <= 0.5:
        F = math.atanh(w)
    else:
        F = _f(x, kc) - _f(xd, kc)
    L = 1.0 if w == 0.0 else F / w
    if abs(w) < 0.03:                       # _series_T by Horner in w^2
        w2 = w * w
        T = 0.0 * w2
        for n in range(6, -1, -1):
            T = T * w2 + 1.0 / (2 * n + 3)
    else:
        T = (F - w) / (w * w * w)
    A = L * kc / D
    ex = (kc - x) * (kc + x)
    exd = (kc - xd) * (kc + xd)
    rb = ex * A / kc
    drb_dx = (-2.0 * x * A + (x * L - kc * w * T) * kc / D) / kc
    drb_dxd = ex * (xd * L + kc * w * T) / (D * exd)
    alpha = -kz * z + dxd * rb
    dalpha = -kz * (dx - dxd) + ddxd * rb + dxd * (drb_dx * dx + drb_dxd * dxd)
    phi = kc * kc * z / ((kc - x) * (kc + x))
    return alpha, dalpha, phi


@_jit
def _fk_jac(q, l1, x, J):
    s, c = math.sin(q[1]), math.cos(q[1])
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    qs = q[2] * s
    x[0] = q[2] * c
    x[1] = l1 * c1 - qs * s1
    x[2] = l1 * s1 + qs * c1
    J[0, 0] = 0.0
    J[0, 1] = -qs
    J[0, 2] = c
    J[1, 0] = -l1 * s1 - qs * c1
    J[1, 1] = -q[2] * c * s1
    J[1, 2] = -s * s1
    J[2, 0] = l1 * c1 - qs * s1
    J[2, 1] = q[2] * c * c1
    J[2, 2] = s * c1


@_jit
def _accel(q1, q2, q3, d1, d2, d3, t1, t2, t3, m3, m2, I1, I2, l1, fv, fc, eps, g):
    """RRPDynamics._accel: qdd from M qdd = tau - C qd - G - F (LDL^T, M23 = 0)."""
    s, c = math.sin(q2), math.cos(q2)
    m11 = m3 * q3 * q3 * s * s + (m2 + m3) * l1 * l1 + I1
    m12 = m3 * q3 * l1 * c
    m13 = m3 * l1 * s
    m22 = m3 * q3 * q3 + I2
    m33 = m3
    h1 = m3 * ((q3 * q3 * s * c * d2 + q3 * s * s * d3) * d1
               + (q3 * q3 * s * c * d1 - l1 * q3 * s * d2 + l1 * c * d3) * d2
               + (q3 * s * s * d1 + l1 * c * d2) * d3)
    h2 = m3 * (-q3 * q3 * s * c * d1 * d1 + q3 * d3 * d2 + q3 * d2 * d3)
    h3 = m3 * (-q3 * s * s * d1 * d1 - q3 * d2 * d2)
    r1 = t1 - h1 - (fv * d1 + fc * math.tanh(d1 / eps))
    r2 = t2 - h2 + m3 * g * q3 * s - (fv * d2 + fc * math.tanh(d2 / eps))
    r3 = t3 - h3 - m3 * g * c - (fv * d3 + fc * math.tanh(d3 / eps))
    D1 = m11
    L21 = m12 / D1
    L31 = m13 / D1
    D2 = m22 - L21 * L21 * D1
    L32 = -L21 * L31 * D1 / D2
    D3 = m33 - L31 * L31 * D1 - L32 * L32 * D2
    y1 = r1
    y2 = r2 - L21 * y1
    y3 = r3 - L31 * y1 - L32 * y2
    a3 = y3 / D3
    a2 = y2 / D2 - L32 * a3
    a1 = y1 / D1 - L21 * a2 - L31 * a3
    return a1, a2, a3


@_jit
def _rk4(q, dq, tau, dt, substeps, m3, pl):
    """integrator.rk4_hold for one arm, in place; pl = (m2, I1, I2, l1, fv, fc, eps, g)."""
    m2, I1, I2, l1, fv, fc, eps, g = pl[0], pl[1], pl[2], pl[3], pl[4], pl[5], pl[6], pl[7]
    h = dt / substeps
    t1, t2, t3 = tau[0], tau[1], tau[2]
    s = np.empty(6)
    k = np.empty((4, 6))
    y = np.empty(6)
    for i in range(3):
        s[i] = q[i]
        s[3 + i] = dq[i]
    for _ in range(substeps):
        for stage in range(4):
            if stage == 0:
                for i in range(6):
                    y[i] = s[i]
            elif stage < 3:
                for i in range(6):
                    y[i] = s[i] + 0.5 * h * k[stage - 1, i]
            else:
                for i in range(6):
                    y[i] = s[i] + h * k[2, i]
            a1, a2, a3 = _accel(y[0], y[1], y[2], y[3], y[4], y[5], t1, t2, t3, m3, m2,
                                I1, I2, l1, fv, fc, eps, g)
            k[stage, 0], k[stage, 1], k[stage, 2] = y[3], y[4], y[5]
            k[stage, 3], k[stage, 4], k[stage, 5] = a1, a2, a3
        for i in range(6):
            s[i] = s[i] + (h / 6.0) * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
    for i in range(3):
        q[i] = s[i]
        dq[i] = s[3 + i]


@_jit
def _step(i, qm, dqm, xd, dxd, ddxd, h, W, p_hat, S_prev, om_prev, dp_prev, active,
          cp, ck, ck2, kidx, l1, tau, out_x, out_z, out_om, out_tx, out_margin, out_short,
          scratch, factored, fidx, fval, fcount, E):
    """IblfController.step for robot i (batch semantics).

    Returns (saturated, violation, limited): limited = the nominal command J^T tau_x
    exceeds a limit (``tau_unsaturated`` of the numpy path).

    cp rows: kc, kz, kw, gamma, sigma, sigma_p, delta, limit, brake zone, brake stiffness;
    cp[10] = (decel, gain, r_min, decel_r, gain_r, stiff_r, spin, 0, ...).
    """
    kc, kz, kw, gam, sig, sigp = cp[0], cp[1], cp[2], cp[3], cp[4], cp[5]
    dlt, lim = cp[6], cp[7]
    nodes = W.shape[2]
    # forward Euler of (22)-(23) with the previous derivative
    wn = scratch[15]                    # |W_i| per axis after the step, (3,)
    if h > 0.0 and active[i]:
        for a in range(3):
            hg = h * gam[a]
            fw = 1.0 - hg * sig[a]
            ho = hg * om_prev[i, a]
            acc = 0.0
            for j in range(nodes):
                w_ = W[i, a, j] * fw
                w_ = w_ - ho * S_prev[i, j]
                W[i, a, j] = w_
                acc += w_ * w_
            wn[a] = math.sqrt(acc)
            p_hat[i, a] = max(p_hat[i, a] + h * dp_prev[i, a], 0.0)
    else:
        for a in range(3):
            acc = 0.0
            for j in range(nodes):
                acc += W[i, a, j] * W[i, a, j]
            wn[a] = math.sqrt(acc)
    x = scratch[0]
    dx = scratch[1]
    J = np.empty((3, 3))
    _fk_jac(qm, l1, x, J)
    viol = False
    for a in range(3):
        dx[a] = J[a, 0] * dqm[0] + J[a, 1] * dqm[1] + J[a, 2] * dqm[2]
        out_margin[a] = 1.0 - abs(x[a]) / kc[a]
        if out_margin[a] <= 0.0:
            viol = True
    alpha = scratch[2]
    dal = scratch[3]
    phi = scratch[4]
    om = scratch[5]
    for a in range(3):
        xs = 0.0 if out_margin[a] <= 0.0 else x[a]
        alpha[a], dal[a], phi[a] = _axis(xs, dx[a], xd[a], dxd[a], ddxd[a], kc[a], kz[a])
        out_z[a] = x[a] - xd[a]
        om[a] = dx[a] - alpha[a]
    # S(Z), Z = [x, dx, alpha, dalpha]: |zk|^2 - 2 zk.ck + |ck|^2 as RBFNetwork
    Z = scratch[6]
    for a in range(3):
        Z[a], Z[3 + a], Z[6 + a], Z[9 + a] = x[a], dx[a], alpha[a], dal[a]
    zk = scratch[7]
    zz = 0.0
    for m in range(12):
        zk[m] = Z[m] * cp[11, m]
        zz += zk[m] * zk[m]
    S = S_prev[i]                        # the previous S is spent: overwrite in place
    ws = scratch[8]
    ws[0] = 0.0
    ws[1] = 0.0
    ws[2] = 0.0
    if factored:
        # exp(-sum_m u_m^2) = prod_m exp(-u_m^2): one exp per distinct centre value of
        # each input (a 20 x 20 grid: 40 exps instead of 400); equal to the distance form
        # of RBFNetwork to rounding
        for mm in range(kidx.size):
            m = kidx[mm]
            for v in range(fcount[mm]):
                u = zk[m] - fval[mm, v]
                E[mm, v] = math.exp(-(u * u))
        for j in range(nodes):
            sj = 1.0
            for mm in range(kidx.size):
                sj *= E[mm, fidx[j, mm]]
            S[j] = sj
            ws[0] += W[i, 0, j] * sj
            ws[1] += W[i, 1, j] * sj
            ws[2] += W[i, 2, j] * sj
    else:
        for j in range(nodes):
            dot = 0.0
            for m in kidx:
                dot += zk[m] * ck[j, m]
            d2 = zz - 2.0 * dot + ck2[j]
            sj = math.exp(-max(d2, 0.0))
            S[j] = sj
            ws[0] += W[i, 0, j] * sj
            ws[1] += W[i, 1, j] * sj
            ws[2] += W[i, 2, j] * sj
    tx = out_tx
    tw = scratch[9]
    for a in range(3):
        tw[a] = math.tanh(om[a] / dlt[a])
        tx[a] = -kw[a] * om[a] - phi[a] + ws[a] - p_hat[i, a] * tw[a]
    raw = scratch[10]
    over = False
    for j in range(3):
        raw[j] = tx[0] * J[0, j] + tx[1] * J[1, j] + tx[2] * J[2, j]
        if abs(raw[j]) > lim[j]:
            over = True
    limited = over                  # the nominal command exceeds a limit
    # the safety filter: brake, keep-out wall, spin brake
    decel, gain = cp[10, 0], cp[10, 1]
    zone, stiff = cp[8], cp[9]
    brake = scratch[11]
    boxb = scratch[16]                  # the box's part of the brake
    braking = False
    for a in range(3):
        s_ = _sign(x[a])
        v = s_ * dx[a]
        hh = kc[a] - abs(x[a])
        push = gain * max(v - math.sqrt(2.0 * decel * max(hh, 0.0)), 0.0)
        push = push + stiff[a] * max(zone[a] - hh, 0.0)
        brake[a] = -s_ * push
        boxb[a] = brake[a]
    r = math.sqrt(x[1] ** 2 + x[2] ** 2)
    sr = r if r > 0.0 else 1.0
    n1, n2 = x[1] / sr, x[2] / sr
    hr = r - cp[10, 2]
    vr = -(n1 * dx[1] + n2 * dx[2])
    pr = (cp[10, 4] * max(vr - math.sqrt(2.0 * cp[10, 3] * max(hr, 0.0)), 0.0)
          + cp[10, 5] * max(cp[10, 7] - hr, 0.0))
    brake[1] = brake[1] + n1 * pr
    brake[2] = brake[2] + n2 * pr
    spin = scratch[12]
    for j in range(3):
        if j < 2:
            ex_ = max(abs(dqm[j]) - cp[10, 6], 0.0)
            spin[j] = -_sign(dqm[j]) * cp[10, 8] * ex_
        else:
            spin[j] = 0.0
        if brake[j] != 0.0 or spin[j] != 0.0:
            braking = True
    pick = over or braking
    for j in range(3):
        out_short[j] = 0.0
    if pick or viol:
        ts = scratch[13]
        tt = scratch[14]
        # saturation.yield_to_safety: tracking does not push against an acting barrier
        ft = scratch[17]
        for a in range(3):
            fa = tx[a] + phi[a]
            ft[a] = 0.0 if (boxb[a] != 0.0 and boxb[a] * fa < 0.0) else fa
        if pr > 0.0 and r > 0.0:
            c_ = n1 * ft[1] + n2 * ft[2]
            if c_ < 0.0:
                ft[1] = ft[1] - c_ * n1
                ft[2] = ft[2] - c_ * n2
        for j in range(3):
            ts[j] = ((brake[0] - phi[0]) * J[0, j] + (brake[1] - phi[1]) * J[1, j]
                     + (brake[2] - phi[2]) * J[2, j]) + spin[j]
            tt[j] = ft[0] * J[0, j] + ft[1] * J[1, j] + ft[2] * J[2, j]
        # saturation.allocate
        sigma_ = 1.0
        for j in range(3):
            sf = max(abs(ts[j]) - lim[j], 0.0)
            out_short[j] = sf
            tsc = min(max(ts[j], -lim[j]), lim[j])
            room = lim[j] - tsc if tt[j] >= 0.0 else lim[j] + tsc
            aa = abs(tt[j])
            if aa > room and not sf > 0.0:
                sigma_ = min(sigma_, room / (aa if aa > 0.0 else 1.0))
        sigma_ = min(max(sigma_, 0.0), 1.0)
        if pick:
            for j in range(3):
                tsc = min(max(ts[j], -lim[j]), lim[j])
                tj = tsc if out_short[j] > 0.0 else tsc + sigma_ * tt[j]
                raw[j] = min(max(tj, -lim[j]), lim[j])
        if sigma_ < 1.0:
            over = True
        if viol:
            # saturation.push_back, and tau_x = -sign(x_i) on the violated axes
            p0 = np.empty(3)
            for a in range(3):
                p0[a] = min(max(x[a], -kc[a]), kc[a]) - x[a]
            big = 0.0
            for j in range(3):
                raw[j] = p0[0] * J[0, j] + p0[1] * J[1, j] + p0[2] * J[2, j]
                big = max(big, abs(raw[j]))
            den = 0.05 * big if big > 0.0 else 1.0
            for j in range(3):
                raw[j] = min(max(raw[j] / den, -1.0), 1.0) * lim[j]
            for a in range(3):
                tx[a] = -_sign(x[a]) if out_margin[a] <= 0.0 else 0.0
    for j in range(3):
        tau[j] = min(max(raw[j], -lim[j]), lim[j])
    act = not (over or viol)
    active[i] = act
    for a in range(3):
        om_prev[i, a] = om[a]
        dp_prev[i, a] = om[a] * tw[a] - sigp[a] * p_hat[i, a]
        out_x[a] = x[a]
        out_om[a] = om[a]
    return over, viol, limited


@njit(cache=True, parallel=True, nogil=True)
def _block(k0, nsteps, steps, dt_ns, q, dq, tau, W, p_hat, S_prev, om_prev, dp_prev,
           active, m3s, cp, ck, ck2, kidx, factored, fidx, fval, fcount, pl, lim_plant,
           substeps, refs, noise_q,
           noise_v, dist, t_on, t_off, dist_start, late_from, max_dt, sums, peaks,
           counts, rec, rec_flags, record, track, track_out, status):
    """Samples k0 .. k0 + nsteps - 1 for every robot (in parallel)."""
    n = q.shape[0]
    dt = dt_ns * 1e-9
    dtf = pl[8]                         # the plant's dt: arm.t = k dt
    for i in prange(n):
        if status[i] != 0:
            continue
        scratch = np.empty((18, 12))
        E = np.empty(fval.shape)
        qm = np.empty(3)
        dqm = np.empty(3)
        xo = np.empty(3)
        zo = np.empty(3)
        omo = np.empty(3)
        txo = np.empty(3)
        mo = np.empty(3)
        so = np.empty(3)
        ti = np.empty(3)
        xt = np.empty(3)
        Jt = np.empty((3, 3))
        for kk in range(nsteps):
            k = k0 + kk
            t = (k * dt_ns) * 1e-9
            for a in range(3):
                qm[a] = q[i, a] + noise_q[kk, i, a]
                dqm[a] = dq[i, a] + noise_v[kk, i, a]
            h = 0.0
            if k > 0:
                h = min(dt, max_dt)
            sat, viol, limited = _step(i, qm, dqm, refs[k, 0], refs[k, 1], refs[k, 2], h,
                                       W, p_hat, S_prev, om_prev, dp_prev, active, cp,
                                       ck, ck2, kidx, pl[3], tau[i], xo, zo, omo, txo,
                                       mo, so, scratch, factored, fidx, fval, fcount, E)
            # summary: the true position at t_k
            _fk_jac(q[i], pl[3], xt, Jt)
            anyv = False
            nz2 = 0.0
            nt2 = 0.0
            for a in range(3):
                rr = abs(xt[a]) / cp[0, a]
                if rr >= 1.0:
                    anyv = True
                peaks[0, i, a] = max(peaks[0, i, a], rr)
                peaks[1, i, a] = max(peaks[1, i, a], abs(tau[i, a]))
                peaks[2, i, a] = max(peaks[2, i, a], so[a])
                peaks[3, i, a] = max(peaks[3, i, a], scratch[15, a])
                if t >= late_from:
                    sums[0, i, a] += zo[a] * zo[a]
                nz2 += zo[a] * zo[a]
                nt2 += tau[i, a] * tau[i, a]
            if anyv:
                counts[0, i] += 1
            if limited:
                counts[1, i] += 1
            sums[1, i, 0] += nz2
            peaks[4, i, 0] = max(peaks[4, i, 0], math.sqrt(nz2))
            sums[1, i, 1] += nt2
            if record:
                rk = rec[:, k, i]
                for a in range(3):
                    rk[0, a] = xo[a]
                    rk[1, a] = refs[k, 0, a]
                    rk[2, a] = zo[a]
                    rk[3, a] = omo[a]
                    rk[4, a] = tau[i, a]
                    rk[5, a] = txo[a]
                    rk[7, a] = p_hat[i, a]
                    rk[8, a] = mo[a]
                    rk[9, a] = qm[a]
                    rk[10, a] = dqm[a]
                    rk[11, a] = so[a]
                for a in range(3):
                    rk[6, a] = scratch[15, a]
                rec_flags[0, k, i] = viol
                rec_flags[1, k, i] = sat
            if i == track:
                for a in range(3):
                    track_out[0, k, a] = xt[a]
                    track_out[1, k, a] = refs[k, 0, a]
            if k < steps:
                for a in range(3):
                    ti[a] = min(max(tau[i, a], -lim_plant[a]), lim_plant[a])
                    if k * dtf >= dist_start and t >= t_on[i] and t < t_off[i]:
                        ti[a] = ti[a] + dist[i, a]
                _rk4(q[i], dq[i], ti, dt, substeps, m3s[i], pl)
                bad = False
                for a in range(3):
                    if not (abs(q[i, a]) <= 1e3 and abs(dq[i, a]) <= 1e4):
                        bad = True
                if bad:
                    status[i] = k + 1
                    break
    return 0
