"""Algorithm 1's step for a bank of K dSARSA(λ)k slaves, as plain functions on flat buffers.

This is the one implementation of the slave's arithmetic. The functions use only indexing,
integer and float arithmetic and `math.exp`, so the same source runs in two modes:

  * interpreted: the buffers are Python lists and the functions run as written (what each
    slave process of the service runs: no compiler to import or load);
  * compiled: the buffers are numpy arrays and `dsarsa.slave.compiled` hands the functions
    to numba (the in-process runner, the agents API and the figures).

Both modes do the same IEEE-754 double operations in the same order (numba is not asked
for fast-math, so nothing is fused or reordered), so they give the same bits; the tests
hold them so. `DSarsaBank` (slave/bank.py) owns the buffers and drives these functions.

The buffers, for K slaves with sorted delays ks over S states and A actions (SA = S·A;
"flat (i, s, a)" is i·SA + s·A + a):

  Q   float[K·SA]   the action values                       (lines 1-3)
  ml  int[K·SA]     the most likely successor of each pair  (Predict's table)
  pos int[K·SA]     where a pair's trace is live, or -1
  live, lv, lsl     the live traces: flat (i, s, a), value and slave i; every other trace
                    is 0.0
  hk, hv            Memorize's counts: an open-addressing table from the flat
                    (i, s, a, s') to its count (an absent key is a zero count)
  st  int[...]      the header below, then ks, t, T, the windows' sums, the proposed
                    actions, the rings of states and actions, the windows' bits
  fs  float[...]    α, γ, γλ, the policy's parameter, the confidences, the ring of
                    rewards, and scratch
  U   float[K·B·2]  two uniforms per decision per slave, a block of B from each slave's
                    own Generator (the bank refills it)

The rings hold the last H (a power of two >= kmax + 3) steps: s_j, a_j and r_j at j & (H-1).
Algorithm 1 reads at most s_{n-2..n}, r_{n-1..n} and a_{n-kmax-2..n-1}.

Skipping the traces that are 0.0 is exact: where a dense table adds αδ·0.0 = ±0.0 to Q, Q
keeps its bits (Q is never -0.0 and αδ is finite).
"""

from __future__ import annotations

import math

# -- st: the header ----------------------------------------------------------------------
K_, S_, A_, H_, W_, B_ = 0, 1, 2, 3, 4, 5  # sizes: slaves, states, actions, ring, window, block
NLIVE, HSIZE, UPOS, FLAGS, POLICY = 6, 7, 8, 9, 10  # live traces, counts' keys, next uniform
# Where the regions start (int_layout's and float_layout's offsets, set once by the bank).
KS, HITS, TRIES, WSUM, OUT, SR, AR, WIN = 11, 12, 13, 14, 15, 16, 17, 18
CONF, RR, AD, DIF, CUM = 19, 20, 21, 22, 23
HEADER = 24
# FLAGS bits: the options of LearnerOptions.
PREDICT, CLEAR, EARLY, TERMINAL, GREEDY_WARMUP, SCOPE_EPISODE = 1, 2, 4, 8, 16, 32
# POLICY codes.
GREEDY, SOFTMAX, EGREEDY = 0, 1, 2
# -- fs: the header ----------------------------------------------------------------------
ALPHA, GAMMA, GL, PARAM = 0, 1, 2, 3
FHEADER = 4
# -- observe's results -------------------------------------------------------------------
PROPOSED, NO_PROPOSAL, NEED_ROOM, NEED_UNIFORMS = 0, 1, 2, 3
EMPTY = -1  # an unused key of the counts' table


def int_layout(K: int, H: int, W: int) -> tuple[int, int, int, int, int, int, int, int, int]:
    """st's offsets: ks, t, T, window sums, proposals, states ring, actions ring, windows;
    and st's size last."""
    ks = HEADER
    hits, tries, wsum, out = ks + K, ks + 2 * K, ks + 3 * K, ks + 4 * K
    sr = ks + 5 * K
    ar = sr + H
    win = ar + H
    return ks, hits, tries, wsum, out, sr, ar, win, win + K * W


def float_layout(K: int, H: int, A: int) -> tuple[int, int, int, int, int, int]:
    """fs's offsets: confidences, rewards ring, αδ per slave, the warm-up diagnostic's
    held - best per slave, softmax's scratch; fs's size last."""
    conf = FHEADER
    rr = conf + K
    ad = rr + H
    dif = ad + K
    cum = dif + K
    return conf, rr, ad, dif, cum, cum + A


def _slot(hk, key):
    """The counts table's slot of `key`: where it is, or the empty slot it would take."""
    mask = len(hk) - 1
    i = ((key ^ (key >> 17)) * 2654435761) & mask
    while hk[i] != key and hk[i] != EMPTY:
        i = (i + 1) & mask
    return i


def count_of(hk, hv, key):
    """Memorize's count of the flat (i, s, a, s') `key` (0 if never seen)."""
    i = _slot(hk, key)
    return hv[i] if hk[i] == key else 0


def rehash(hk, hv, nk, nv):
    """Move every key of (hk, hv) into the empty, larger table (nk, nv)."""
    for j in range(len(hk)):
        if hk[j] != EMPTY:
            i = _slot(nk, hk[j])
            nk[i] = hk[j]
            nv[i] = hv[j]


def compact(pos, live, lv, lsl, st):
    """Drop the live traces that are exactly 0.0 (cleared, or decayed to 0.0), in order."""
    n = 0
    for j in range(st[NLIVE]):
        if lv[j] != 0.0:
            live[n] = live[j]
            lv[n] = lv[j]
            lsl[n] = lsl[j]
            pos[live[n]] = n
            n += 1
        else:
            pos[live[j]] = -1
    st[NLIVE] = n


def select(Q, base, A, kind, param, u0, u1, scratch, c0):
    """π over the row Q[base : base + A] from the uniforms u0, u1 (lines 22-25):

    greedy: the ⌊u0·m⌋-th of the m maximal actions (ties uniform at random);
    egreedy: with u1 < ε the action ⌊u0·A⌋, else greedy;
    softmax: the first action whose cumulative weight exp(β(q - max q)) exceeds u0 times
    the total (scratch[c0 : c0 + A] holds the cumulative weights).

    A NaN in the row makes the maximum NaN, as numpy's max does, and then action 0."""
    top = Q[base]
    for a in range(1, A):
        x = Q[base + a]
        if x > top or x != x:
            top = x
    if kind == SOFTMAX:
        total = 0.0
        for a in range(A):
            total += math.exp(param * (Q[base + a] - top))
            scratch[c0 + a] = total
        cut = u0 * total
        for a in range(A):
            if scratch[c0 + a] > cut:
                return a
        return 0
    if kind == EGREEDY and u1 < param:
        return int(u0 * A)
    ties = 0
    for a in range(A):
        if Q[base + a] == top:
            ties += 1
    pick = int(u0 * ties)
    for a in range(A):
        if Q[base + a] == top:
            if pick == 0:
                return a
            pick -= 1
    return 0


def _traces(Q, pos, live, lv, lsl, st, fs, m, s, n, back, ks, ar, M, SA, A):
    """Lines 12-17 for the first m slaves, each at its (s, a_{n-k-back}): decay every live
    trace by γλ (line 17), clear the other actions of s (lines 14-15, with CLEAR) and set
    the pair's trace to 1 (lines 12-13)."""
    nlive = st[NLIVE]
    gl = fs[GL]
    for j in range(nlive):
        lv[j] *= gl
    if (st[FLAGS] & CLEAR) != 0:
        for i in range(m):
            row = i * SA + s * A
            for a in range(A):
                p = pos[row + a]
                if p >= 0:
                    lv[p] = 0.0
    for i in range(m):
        at = i * SA + s * A + st[ar + ((n - st[ks + i] - back) & M)]
        p = pos[at]
        if p >= 0:
            lv[p] = 1.0
        else:
            live[nlive] = at
            lv[nlive] = 1.0
            lsl[nlive] = i
            pos[at] = nlive
            nlive += 1
    st[NLIVE] = nlive


def _add_q(Q, live, lv, lsl, st, fs, m, ad):
    """Lines 19-20: Q += αδe for the first m slaves (αδ at fs[ad + i])."""
    if st[K_] == 1:  # one slave (each slave process): no slave to tell apart
        x = fs[ad]
        for j in range(st[NLIVE]):
            Q[live[j]] += x * lv[j]
        return
    for j in range(st[NLIVE]):
        i = lsl[j]
        if i < m:
            Q[live[j]] += fs[ad + i] * lv[j]


def _learn(Q, ml, pos, live, lv, lsl, hk, hv, st, fs, n):
    """Lines 10-21 and the confidence update, for every slave with n >= k + 2."""
    K, S, A, H, W = st[K_], st[S_], st[A_], st[H_], st[W_]
    ks, hits, tries, wsum, sr, ar, win = st[KS], st[HITS], st[TRIES], st[WSUM], st[SR], st[AR], st[WIN]
    conf, rr, ad, dif = st[CONF], st[RR], st[AD], st[DIF]
    M, SA = H - 1, S * A
    m = 0  # line 10: the slaves with n >= k + 2 (a prefix: ks is sorted)
    while m < K and st[ks + m] <= n - 2:
        m += 1
    if m == 0:
        return
    s2, s1, s0 = st[sr + ((n - 2) & M)], st[sr + ((n - 1) & M)], st[sr + (n & M)]
    flags = st[FLAGS]
    lo = m
    if (flags & GREEDY_WARMUP) != 0:  # the diagnostic: line 18 reads max_a Q(s_{n-1}, a) while n < 2k+3
        lo = 0
        while lo < m and st[ks + lo] < (n - 1) // 2:
            lo += 1
        for i in range(lo, m):
            row = i * SA + s1 * A
            at1 = row + st[ar + ((n - st[ks + i] - 1) & M)]
            best = Q[row]
            for a in range(1, A):
                best = max(best, Q[row + a])
            fs[dif + i] = Q[at1] - best  # held - best, added back after the update
            Q[at1] = best
    _traces(Q, pos, live, lv, lsl, st, fs, m, s2, n, 2, ks, ar, M, SA, A)  # lines 12-17
    alpha, gamma, r = fs[ALPHA], fs[GAMMA], fs[rr + ((n - 1) & M)]
    for i in range(m):  # line 18
        base, k = i * SA, st[ks + i]
        at2 = base + s2 * A + st[ar + ((n - k - 2) & M)]  # (s_{n-2}, a_{n-k-2})
        at1 = base + s1 * A + st[ar + ((n - k - 1) & M)]  # (s_{n-1}, a_{n-k-1})
        fs[ad + i] = alpha * (r + gamma * Q[at1] - Q[at2])
    _add_q(Q, live, lv, lsl, st, fs, m, ad)  # lines 19-20
    for i in range(lo, m):
        at1 = i * SA + s1 * A + st[ar + ((n - st[ks + i] - 1) & M)]
        Q[at1] += fs[dif + i]  # keep the update's own change
    if (flags & PREDICT) == 0:
        return
    for i in range(m):
        at1 = i * SA + s1 * A + st[ar + ((n - st[ks + i] - 1) & M)]
        guess = ml[at1]  # ŝ_n = Predict(s_{n-1}, {a_{n-k-1}})
        hit = 1 if guess == s0 else 0
        st[hits + i] += hit  # if ŝ_n = s_n then t <- t + 1
        st[tries + i] += 1  # T <- T + 1
        if W:  # the window of the last W predictions: slot T mod W holds the oldest
            slot = win + i * W + (st[tries + i] - 1) % W
            st[wsum + i] += hit - st[slot]
            st[slot] = hit
            fs[conf + i] = st[wsum + i] / min(st[tries + i], W)
        else:
            fs[conf + i] = st[hits + i] / st[tries + i]  # conf_n <- t / T
        row = at1 * S  # line 21: Memorize(s_{n-1}, a_{n-k-1}, s_n), keeping ml the arg-max
        j = _slot(hk, row + s0)
        if hk[j] == EMPTY:
            hk[j] = row + s0
            hv[j] = 0
            st[HSIZE] += 1
        hv[j] += 1
        c_new = hv[j]
        c_old = count_of(hk, hv, row + guess)  # c_new itself if guess is s_n
        if c_new > c_old or (c_new == c_old and s0 < guess):  # ties to the lowest state
            ml[at1] = s0


def _terminal(Q, pos, live, lv, lsl, st, fs, n):
    """The final transition into a terminal s_n: δ = r_n - Q(s_{n-1}, a_{n-k-1}), for the
    slaves with n >= k + 1."""
    K, S, A, H = st[K_], st[S_], st[A_], st[H_]
    ks, sr, ar, rr, ad = st[KS], st[SR], st[AR], st[RR], st[AD]
    M, SA = H - 1, S * A
    m = 0
    while m < K and st[ks + m] <= n - 1:
        m += 1
    if m == 0:
        return
    s1 = st[sr + ((n - 1) & M)]
    _traces(Q, pos, live, lv, lsl, st, fs, m, s1, n, 1, ks, ar, M, SA, A)
    alpha, r = fs[ALPHA], fs[rr + (n & M)]
    for i in range(m):
        at = i * SA + s1 * A + st[ar + ((n - st[ks + i] - 1) & M)]
        fs[ad + i] = alpha * (r - Q[at])
    _add_q(Q, live, lv, lsl, st, fs, m, ad)


def predict(ml, st, n, i):
    """ŝ_{n+k} = Predict(s_n, {a_{n-k}, ..., a_{n-1}}) for slave i (line 22), or s_n where
    it does not predict yet (line 25); n is the step last observed."""
    S, A, M = st[S_], st[A_], st[H_] - 1
    ar = st[AR]
    s = st[st[SR] + (n & M)]
    k = st[st[KS] + i]
    flags = st[FLAGS]
    if (flags & PREDICT) != 0 and k > 0 and (n >= k + 2 or (flags & EARLY) != 0):
        base = i * S * A
        for j in range(max(0, n - k), n):  # the pending a_{max(0,n-k)..n-1}
            s = ml[base + s * A + st[ar + (j & M)]]
    return s


def observe(Q, ml, pos, live, lv, lsl, hk, hv, st, fs, U, n, action, reward, state, last, done):
    """Step n's feedback (a_{n-1}, r_n, s_n) into every slave: record it, learn (lines
    10-21), and propose (lines 22-25) into st's proposals, or at an episode's last step
    make the terminal update instead. Returns PROPOSED or NO_PROPOSAL; or, changing
    nothing, NEED_ROOM (the bank grows the live traces or the counts) or NEED_UNIFORMS."""
    K, S, A, H, W, B = st[K_], st[S_], st[A_], st[H_], st[W_], st[B_]
    if st[NLIVE] + 2 * K > len(live) or 2 * (st[HSIZE] + K) > len(hk):
        return NEED_ROOM
    if not last and st[UPOS] == B:
        return NEED_UNIFORMS
    hits, tries, wsum, out, sr, ar, win = st[HITS], st[TRIES], st[WSUM], st[OUT], st[SR], st[AR], st[WIN]
    conf, rr, cum = st[CONF], st[RR], st[CUM]
    M = H - 1
    flags = st[FLAGS]
    if n == 0:  # lines 4-7 (and the slaves' t and T)
        for j in range(st[NLIVE]):
            pos[live[j]] = -1
        st[NLIVE] = 0
        st[sr] = state
        fs[rr] = 0.0
        if (flags & SCOPE_EPISODE) != 0:
            for i in range(K):
                st[hits + i] = 0
                st[tries + i] = 0
                st[wsum + i] = 0
                fs[conf + i] = 0.0
            for j in range(win, win + K * W):
                st[j] = 0
    else:
        st[ar + ((n - 1) & M)] = action  # a_{n-1}, executed by the master
        fs[rr + (n & M)] = reward  # r_n
        st[sr + (n & M)] = state  # s_n
    if last:
        if (flags & TERMINAL) != 0:  # learn the episode's last transitions (Algorithm 1 never does)
            _learn(Q, ml, pos, live, lv, lsl, hk, hv, st, fs, n)
            if done:
                _terminal(Q, pos, live, lv, lsl, st, fs, n)
        return NO_PROPOSAL
    _learn(Q, ml, pos, live, lv, lsl, hk, hv, st, fs, n)
    # Line 8 and line 25 at n = 0 both select a_0: one selection, one draw (our reading).
    u = st[UPOS]
    kind, param = st[POLICY], fs[PARAM]
    for i in range(K):  # lines 22-25
        s = predict(ml, st, n, i)
        at = (i * B + u) * 2
        st[out + i] = select(Q, i * S * A + s * A, A, kind, param, U[at], U[at + 1], fs, cum)
    st[UPOS] = u + 1
    return PROPOSED
