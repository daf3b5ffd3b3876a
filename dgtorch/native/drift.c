/* Adaptive sampling with drifting elites: the sequential program itself
 * (tests/qd_oracles.py, docs/variants.md), recursive re-adds included, run one replication
 * after another in arrival order. A sample missing from the table is fetched through the
 * caller's callback, together with the samples the program is likely to ask for next (the
 * individual's next ones, the members of its cell, the next offspring's first ones), which
 * the callback evaluates in one batch and adds to the table. The table may be reallocated
 * by the callback: its pointers are re-read from table_state (key, fitness, descriptors,
 * validity pointers and mask) after each call.
 *
 * The same program also runs as an optimistic pass (optimistic > 0): a missing sample is
 * requested and replaced by a guess instead of fetched, every cell is backed up before its
 * first edit after the first miss, and at the end what the pass did after its last
 * offspring boundary before that miss is restored (native/adaptive.py fetches the requests
 * and runs the next pass from there).
 *
 * No grid arithmetic: an individual's cell is the one its last sample's slot holds (the
 * caller's fetch looked it up with the container's grid), the offspring's first cells
 * come from the caller, and a guessed sample leaves the cell as it was. A request hands
 * over the descriptor sums before its sample (or chains to the request of the
 * individual's previous sample, made in the same fetch): a state that took a guess is
 * never sent (its next samples chain to the guessed one's request). Build with
 * -ffp-contract=off.
 */

#include "adaptive.h"

typedef int64_t (*fetch_callback)(int64_t n);

/* Re-adds of drifted members nest (a re-add can challenge a cell whose drifted members are
 * re-added in turn); past this depth the run stops (failed = 2) rather than overflow the
 * C stack. */
#define MAX_NESTING 2000
#define GUESS (-2) /* table slot of a guessed sample (optimistic pass) */

/* The first `bytes` of row c of `cells` to row b of `backup` (save), or back. */
static inline void move_rows(void *cells, void *backup, int64_t c, int64_t b, int64_t row_bytes,
                             int64_t bytes, int save) {
    char *cell = (char *)cells + c * row_bytes, *back = (char *)backup + b * row_bytes;
    if (save) memcpy(back, cell, bytes);
    else memcpy(cell, back, bytes);
}

#define DRIFT(T)                                                                           \
    typedef struct {                                                                       \
        int64_t depth, G, d, cells_per_rep, max_burst, first_burst, lookahead, member_extra;\
        int64_t speculate;                                                                 \
        int64_t *counts; T *s_geno, *s_fit, *s_desc; int64_t *s_uid, *s_n;                 \
        double *s_sumf, *s_sumbd;                                                          \
        const int64_t *table_state;                                                        \
        int64_t req_cap, nreq; int64_t *req_uid, *req_k; T *req_geno;                      \
        int64_t *req_pred; double *req_base; /* the sums before each request's sample */   \
        /* this fetch's requests, as a hash set: keys, and the row of each key */          \
        int64_t *seen, seen_mask, *seen_slot, *seen_row;                                   \
        fetch_callback fetch;                                                              \
        int64_t *w_order; T *w_geno; int64_t *w_uid, *w_n; double *w_sumf, *w_sumbd;       \
        /* offspring of the replication being run, for look-ahead requests */             \
        const T *x_geno; const int64_t *x_uid, *x_n; const double *x_sumbd;                \
        const uint8_t *x_dead; const int64_t *x_cell, *queue;                              \
        int64_t queue_next, queue_end;                                                     \
        int64_t rep, *evals, *rejected, failed, nesting;                                   \
        /* optimistic > 0: a pass where missing samples are guessed and requested (that   \
         * many per miss), and every cell is backed up before its first edit so that the   \
         * pass can be undone */                                                           \
        int64_t optimistic, misses, n_touched, touched_cap;                                \
        uint8_t *touched; int64_t *touched_list, *b_count; T *b_geno, *b_fit, *b_desc;    \
        int64_t *b_uid, *b_n; double *b_sumf, *b_sumbd;                                    \
    } drift_ctx_##T;                                                                       \
    /* slot: the table slot of the individual's last sample (its next one is usually the  \
     * next slot of the same block), -1 if none; cell: the flat cell of its mean           \
     * descriptor, -1 when off the grid */                                                 \
    typedef struct { T *geno; int64_t uid, n; double sumf; double *sumbd; uint8_t dead;    \
                     int64_t slot, cell; }                                                 \
        drift_ind_##T;                                                                     \
                                                                                           \
    /* The table slot of (uid, k), or -1 (the table as the callback last left it). */    \
    static inline int64_t drift_find_##T(drift_ctx_##T *x, int64_t uid, int64_t k) {      \
        return table_find(x->table_state[4], (const int64_t *)x->table_state[0], uid, k);  \
    }                                                                                      \
                                                                                           \
    /* The request set's slot of (uid, k): where it is, or the free slot it would take. */\
    static inline int64_t drift_seen_slot_##T(drift_ctx_##T *x, int64_t key) {            \
        int64_t h = (int64_t)(mix64((uint64_t)key) & (uint64_t)x->seen_mask);              \
        while (x->seen[h] != -1 && x->seen[h] != key) h = (h + 1) & x->seen_mask;          \
        return h;                                                                          \
    }                                                                                      \
                                                                                           \
    /* The row of this fetch's request of (uid, k), or -1. */                              \
    static inline int64_t drift_requested_##T(drift_ctx_##T *x, int64_t uid, int64_t k) {  \
        int64_t h = drift_seen_slot_##T(x, table_key(uid, k));                             \
        return x->seen[h] == -1 ? -1 : x->seen_row[h];                                     \
    }                                                                                      \
                                                                                           \
    /* Requests for samples n .. n + count - 1 of an individual holding n samples with     \
     * descriptor sums sumbd: those not in the table nor asked already in this fetch. Each \
     * carries the sums before its sample: sumbd for sample n, a slot's for the sample     \
     * after one in the table, else a link to the request of the previous sample. In an    \
     * optimistic pass an individual whose last sample was a guess has that sample         \
     * requested in this pass (guessed samples are requested, and its next ones cannot be  \
     * in the table when that one is not): its requests chain to it, and its own sums,     \
     * built on the guess, are never sent. */                                              \
    static void drift_request_##T(drift_ctx_##T *x, const T *geno, int64_t uid, int64_t n,\
                                  const double *sumbd, int64_t count) {                    \
        int64_t pred = x->optimistic && n > 0 ? drift_requested_##T(x, uid, n - 1) : -1;   \
        const double *before = sumbd;                                                      \
        const double *h_sums = (const double *)x->table_state[2];                          \
        for (int64_t k = n; k < n + count && x->nreq < x->req_cap; k++) {                  \
            int64_t h = drift_find_##T(x, uid, k);                                         \
            if (h >= 0) { before = h_sums + h * x->d; pred = -1; continue; }               \
            int64_t key = table_key(uid, k), s = drift_seen_slot_##T(x, key);              \
            if (x->seen[s] != -1) { pred = x->seen_row[s]; continue; } /* asked already */ \
            int64_t r = x->nreq++;                                                         \
            x->seen[s] = key; x->seen_row[s] = r; x->seen_slot[r] = s;                     \
            x->req_uid[r] = uid; x->req_k[r] = k; x->req_pred[r] = pred;                   \
            if (pred < 0)                                                                  \
                for (int64_t e = 0; e < x->d; e++) x->req_base[r * x->d + e] = before[e];  \
            for (int64_t g = 0; g < x->G; g++) x->req_geno[r * x->G + g] = geno[g];        \
            pred = r;                                                                      \
        }                                                                                  \
    }                                                                                      \
                                                                                           \
    /* The request set emptied (its slots known from the requests). */                   \
    static void drift_forget_requests_##T(drift_ctx_##T *x) {                              \
        for (int64_t r = 0; r < x->nreq; r++) x->seen[x->seen_slot[r]] = -1;               \
    }                                                                                      \
                                                                                           \
    /* A challenge of cell: each member's next sample, and a few more for a member that    \
     * drifts out and is re-added elsewhere. */                                            \
    static void drift_speculate_members_##T(drift_ctx_##T *x, int64_t cell) {              \
        for (int64_t m = 0; m < x->counts[cell]; m++) {                                    \
            int64_t s = cell * x->depth + m;                                               \
            drift_request_##T(x, x->s_geno + s * x->G, x->s_uid[s], x->s_n[s], x->s_sumbd + s * x->d,\
                              1 + (x->speculate ? x->member_extra : 0));                   \
        }                                                                                  \
    }                                                                                      \
                                                                                           \
    /* Requests for an individual aiming at cell: enough of its next samples to catch up   \
     * with the cell's best member (at least burst, at most max_burst), and the members'   \
     * next samples when the cell is full (a challenge may follow). */                     \
    static void drift_speculate_##T(drift_ctx_##T *x, const T *geno, int64_t uid, int64_t n,\
                                    const double *sumbd, int64_t cell, int64_t burst) {    \
        int64_t want = burst;                                                              \
        if (cell >= 0 && x->counts[cell] > 0 && x->s_n[cell * x->depth] - n > want)        \
            want = x->s_n[cell * x->depth] - n;                                            \
        if (want > x->max_burst) want = x->max_burst;                                      \
        drift_request_##T(x, geno, uid, n, sumbd, want);                                   \
        if (x->speculate && cell >= 0 && x->counts[cell] == x->depth)                      \
            drift_speculate_members_##T(x, cell);                                          \
    }                                                                                      \
                                                                                           \
    /* The next offspring, each with what its first cell suggests it will need. */        \
    static void drift_lookahead_##T(drift_ctx_##T *x) {                                    \
        for (int64_t q = x->queue_next; q < x->queue_end && q < x->queue_next + x->lookahead; q++) {\
            int64_t o = x->queue[q];                                                       \
            int64_t first = x->x_dead[o] ? -1 : x->x_cell[o];                              \
            if (first >= 0)                                                                \
                drift_speculate_##T(x, x->x_geno + o * x->G, x->x_uid[o], x->x_n[o],       \
                                    x->x_sumbd + o * x->d, first, x->first_burst);         \
        }                                                                                  \
    }                                                                                      \
                                                                                           \
    /* The requests made so far and the look-ahead's, evaluated by the callback (-1 and   \
     * failed = 1 when it failed). */                                                      \
    static int64_t drift_fetch_##T(drift_ctx_##T *x) {                                     \
        drift_lookahead_##T(x);                                                            \
        drift_forget_requests_##T(x);                                                      \
        if (x->fetch(x->nreq) != 0) { x->failed = 1; return -1; }                          \
        return 0;                                                                          \
    }                                                                                      \
                                                                                           \
    /* Optimistic pass, sample n of an individual (n samples, sums sumbd) not in the      \
     * table: ask for it (and its next optimistic - 1 samples) and go on with a guess. */  \
    static int64_t drift_guess_##T(drift_ctx_##T *x, const T *geno, int64_t uid, int64_t n,\
                                   const double *sumbd) {                                  \
        drift_request_##T(x, geno, uid, n, sumbd, x->optimistic);                          \
        x->misses++;                                                                       \
        return GUESS;                                                                      \
    }                                                                                      \
                                                                                           \
    /* The k first members of cell c into backup b (save) or back from it. */            \
    static void drift_move_members_##T(drift_ctx_##T *x, int64_t c, int64_t b, int64_t k,  \
                                       int save) {                                         \
        int64_t depth = x->depth, G = x->G, d = x->d;                                      \
        move_rows(x->s_geno, x->b_geno, c, b, depth * G * sizeof(T), k * G * sizeof(T), save);\
        move_rows(x->s_fit, x->b_fit, c, b, depth * sizeof(T), k * sizeof(T), save);        \
        move_rows(x->s_desc, x->b_desc, c, b, depth * d * sizeof(T), k * d * sizeof(T), save);\
        int64_t i = sizeof(int64_t), f = sizeof(double);                                   \
        move_rows(x->s_uid, x->b_uid, c, b, depth * i, k * i, save);                       \
        move_rows(x->s_n, x->b_n, c, b, depth * i, k * i, save);                           \
        move_rows(x->s_sumf, x->b_sumf, c, b, depth * f, k * f, save);                     \
        move_rows(x->s_sumbd, x->b_sumbd, c, b, depth * d * f, k * d * f, save);           \
    }                                                                                      \
                                                                                           \
    /* Before the first edit of cell c in an optimistic pass: its count and members backed\
     * up (failed = 3, nothing edited, when the backup is full). */                        \
    static int drift_touch_##T(drift_ctx_##T *x, int64_t c) {                              \
        if (!x->optimistic || x->touched[c]) return 0;                                     \
        if (x->n_touched == x->touched_cap) { x->failed = 3; return -1; }                  \
        int64_t b = x->n_touched++, k = x->counts[c];                                      \
        x->touched[c] = 1; x->touched_list[b] = c; x->b_count[b] = k;                      \
        drift_move_members_##T(x, c, b, k, 1); /* the slots after them hold empty values */\
        return 0;                                                                          \
    }                                                                                      \
                                                                                           \
    /* The cells an optimistic pass edited, as they were before it (restore) or as they   \
     * are (keep); the backup emptied either way. */                                       \
    static void drift_release_##T(drift_ctx_##T *x, int restore) {                         \
        int64_t depth = x->depth, G = x->G, d = x->d;                                      \
        for (int64_t b = 0; b < x->n_touched; b++) {                                       \
            int64_t c = x->touched_list[b];                                                \
            x->touched[c] = 0;                                                             \
            if (!restore) continue;                                                        \
            int64_t k = x->b_count[b];                                                     \
            for (int64_t s = c * depth + k; s < c * depth + x->counts[c]; s++)             \
                a_empty_##T(s, G, d, x->s_geno, x->s_fit, x->s_desc, x->s_uid, x->s_n,     \
                            x->s_sumf, x->s_sumbd);                                        \
            x->counts[c] = k;                                                              \
            drift_move_members_##T(x, c, b, k, 0);                                         \
        }                                                                                  \
        x->n_touched = 0;                                                                  \
    }                                                                                      \
                                                                                           \
    /* The table slot of (uid, k); on a miss, one fetch for it and the likely next ones.   \
     * -1 when the callback failed (the run stops). */                                     \
    static int64_t drift_sample_slot_##T(drift_ctx_##T *x, drift_ind_##T *y, int64_t cell,\
                                         int64_t burst) {                                  \
        int64_t h = table_find_after(x->table_state[4], (const int64_t *)x->table_state[0], y->uid,\
                                     y->n, y->slot);                                       \
        y->slot = h;                                                                       \
        if (h >= 0) return h;                                                              \
        if (x->optimistic) return drift_guess_##T(x, y->geno, y->uid, y->n, y->sumbd);     \
        x->nreq = 0;                                                                       \
        drift_speculate_##T(x, y->geno, y->uid, y->n, y->sumbd, cell, burst);              \
        if (drift_fetch_##T(x) < 0) return -1;                                             \
        h = drift_find_##T(x, y->uid, y->n);                                               \
        y->slot = h;                                                                       \
        if (h < 0) x->failed = 1;                                                          \
        return h;                                                                          \
    }                                                                                      \
                                                                                           \
    /* The members' samples a challenge of cell needs (and the usual extras), fetched. */  \
    static int64_t drift_fetch_members_##T(drift_ctx_##T *x, int64_t cell) {               \
        x->nreq = 0;                                                                       \
        drift_speculate_members_##T(x, cell);                                              \
        return drift_fetch_##T(x);                                                         \
    }                                                                                      \
                                                                                           \
    /* Sample slot h (or a guess) taken: the sums, the count, the flat cell of the new   \
     * mean (-1 off the grid or once a sample was invalid). */                             \
    static void drift_take_##T(drift_ctx_##T *x, int64_t h, int64_t *n, double *sumf,      \
                               double *sumbd, uint8_t *dead, int64_t *cell) {              \
        const double *h_f = (const double *)x->table_state[1];                             \
        const double *h_sums = (const double *)x->table_state[2];                          \
        const int32_t *h_code = (const int32_t *)x->table_state[3];                        \
        if (h == GUESS) { /* the running means: no drift (same cell), no change of rank */\
            double k = (double)*n;                                                         \
            *sumf += *sumf / k;                                                            \
            for (int64_t e = 0; e < x->d; e++) sumbd[e] += sumbd[e] / k;                   \
        } else {                                                                           \
            *sumf += h_f[h];                                                               \
            for (int64_t e = 0; e < x->d; e++) sumbd[e] = h_sums[h * x->d + e];            \
            int64_t code = h_code[h];                                                      \
            *dead |= code == A_DEAD;                                                       \
            *cell = *dead || code < 0 ? -1 : x->rep * x->cells_per_rep + code;             \
        }                                                                                  \
        *n += 1;                                                                           \
        x->evals[x->rep]++;                                                                \
    }                                                                                      \
                                                                                           \
    static void drift_insert_##T(drift_ctx_##T *x, drift_ind_##T *y, int64_t c) {          \
        if (drift_touch_##T(x, c) < 0) return;                                             \
        a_insert_##T(0, c, x->depth, x->G, x->d, y->geno, &y->uid, &y->n, &y->sumf,        \
                     y->sumbd, x->counts, x->s_geno, x->s_fit, x->s_desc, x->s_uid,        \
                     x->s_n, x->s_sumf, x->s_sumbd);                                       \
    }                                                                                      \
                                                                                           \
    static int drift_beaten_##T(drift_ctx_##T *x, drift_ind_##T *y, int64_t c) {           \
        int64_t count = x->counts[c], w = c * x->depth + count - 1;                        \
        return count == x->depth && !(y->sumf / y->n > x->s_sumf[w] / x->s_n[w]);           \
    }                                                                                      \
                                                                                           \
    static void drift_add_##T(drift_ctx_##T *x, drift_ind_##T *y);                         \
    static void drift_add_body_##T(drift_ctx_##T *x, drift_ind_##T *y);                    \
                                                                                           \
    /* Every member of cell c sampled once more: drop the invalid, take out the drifted    \
     * (re-added afterwards, in their order in the cell), sort the rest. */                \
    static void drift_challenge_##T(drift_ctx_##T *x, int64_t c) {                         \
        int64_t depth = x->depth, G = x->G, d = x->d, count = x->counts[c], base = c * depth;\
        for (int64_t m = 0; m < count; m++) /* the members' samples: misses in parallel */ \
            table_prefetch(x->table_state, d, x->s_uid[base + m], x->s_n[base + m]);        \
        if (drift_touch_##T(x, c) < 0) return;                                             \
        for (int64_t m = 0; m < count && !x->optimistic; m++) { /* missing: one fetch */    \
            int64_t s = base + m;                                                          \
            if (drift_find_##T(x, x->s_uid[s], x->s_n[s]) < 0) {                           \
                if (drift_fetch_members_##T(x, c) < 0) return;                             \
                break;                                                                     \
            }                                                                              \
        }                                                                                  \
        T moved_geno[depth * G]; double moved_sumbd[depth * d];                            \
        drift_ind_##T moved[depth];                                                        \
        int64_t kept = 0, n_moved = 0;                                                     \
        for (int64_t m = 0; m < count; m++) {                                              \
            int64_t s = base + m;                                                          \
            int64_t h = drift_find_##T(x, x->s_uid[s], x->s_n[s]);                         \
            if (h < 0 && x->optimistic)                                                    \
                h = drift_guess_##T(x, x->s_geno + s * G, x->s_uid[s], x->s_n[s], x->s_sumbd + s * d);\
            if (h == -1) { x->failed = 1; return; }                                        \
            uint8_t dead = 0;                                                              \
            int64_t cell = c; /* a member's mean lies in its cell */                       \
            drift_take_##T(x, h, &x->s_n[s], &x->s_sumf[s], x->s_sumbd + s * d, &dead, &cell);\
            if (cell < 0) continue; /* invalid: dropped */                                 \
            if (cell == c) { x->w_order[kept++] = m; continue; }                           \
            drift_ind_##T *v = &moved[n_moved];                                            \
            v->geno = moved_geno + n_moved * G; v->sumbd = moved_sumbd + n_moved * d;      \
            for (int64_t g = 0; g < G; g++) v->geno[g] = x->s_geno[s * G + g];             \
            for (int64_t e = 0; e < d; e++) v->sumbd[e] = x->s_sumbd[s * d + e];           \
            v->uid = x->s_uid[s]; v->n = x->s_n[s]; v->sumf = x->s_sumf[s]; v->dead = 0;   \
            v->slot = -1; v->cell = cell;                                                  \
            n_moved++;                                                                     \
        }                                                                                  \
        a_resort_##T(c, depth, G, d, count, kept, x->w_order, x->s_geno, x->s_fit,         \
                     x->s_desc, x->s_uid, x->s_n, x->s_sumf, x->s_sumbd, x->w_geno,        \
                     x->w_uid, x->w_n, x->w_sumf, x->w_sumbd);                             \
        x->counts[c] = kept;                                                               \
        for (int64_t v = 0; v < n_moved && !x->failed; v++) drift_add_##T(x, &moved[v]);   \
    }                                                                                      \
                                                                                           \
    static void drift_add_##T(drift_ctx_##T *x, drift_ind_##T *y) {                        \
        if (x->nesting >= MAX_NESTING) { x->failed = 2; return; }                          \
        x->nesting++;                                                                      \
        drift_add_body_##T(x, y);                                                          \
        x->nesting--;                                                                      \
    }                                                                                      \
                                                                                           \
    static void drift_add_body_##T(drift_ctx_##T *x, drift_ind_##T *y) {                   \
        int64_t c = y->dead ? -1 : y->cell;                                                \
        if (c < 0) { x->rejected[x->rep]++; return; }                                      \
        int64_t cap = 8, used = 1, total = 0, burst = x->first_burst;                      \
        int64_t visit_cell_buf[8], visit_count_buf[8];                                     \
        int64_t *visit_cell = visit_cell_buf, *visit_count = visit_count_buf;              \
        visit_cell[0] = c; visit_count[0] = 1;                                             \
        int outcome = 0; /* 0: loop, 1: insert, 2: gone (rejected, lost, failed) */       \
        while (!outcome) {                                                                 \
            int64_t count = x->counts[c];                                                  \
            if (count > 0 && y->n >= x->s_n[c * x->depth]) break;                          \
            int64_t h = drift_sample_slot_##T(x, y, c, burst);                             \
            if (h == -1) { outcome = 2; break; }                                           \
            burst = 2 * burst < x->max_burst ? 2 * burst : x->max_burst;                   \
            drift_take_##T(x, h, &y->n, &y->sumf, y->sumbd, &y->dead, &y->cell);           \
            c = y->dead ? -1 : y->cell;                                                    \
            total++;                                                                       \
            if (c < 0) { x->rejected[x->rep]++; outcome = 2; break; }                      \
            int64_t v = 0;                                                                 \
            while (v < used && visit_cell[v] != c) v++;                                    \
            if (v == used) {                                                               \
                if (used == cap) { /* grow the visit list */                               \
                    int64_t *cells = malloc(2 * cap * sizeof(int64_t)), *counts = malloc(2 * cap * sizeof(int64_t));\
                    if (!cells || !counts) { free(cells); free(counts); x->failed = 1; outcome = 2; break; }\
                    memcpy(cells, visit_cell, cap * sizeof(int64_t));                      \
                    memcpy(counts, visit_count, cap * sizeof(int64_t));                    \
                    if (visit_cell != visit_cell_buf) { free(visit_cell); free(visit_count); }\
                    visit_cell = cells; visit_count = counts; cap *= 2;                    \
                }                                                                          \
                visit_cell[used] = c; visit_count[used++] = 0;                             \
            }                                                                              \
            visit_count[v]++;                                                              \
            if (x->counts[c] == 0) { outcome = 1; break; }                                 \
            if (drift_beaten_##T(x, y, c)) {                                               \
                drift_challenge_##T(x, c);                                                 \
                if (x->failed) { outcome = 2; break; }                                     \
                if (x->counts[c] == 0) { outcome = 1; break; }                             \
                if (drift_beaten_##T(x, y, c)) { outcome = 2; break; } /* lost */         \
            }                                                                              \
        }                                                                                  \
        if (!outcome) { /* left the loop level with the best member: the majority rule */  \
            int64_t v = 0;                                                                 \
            while (v < used && visit_cell[v] != c) v++;                                    \
            outcome = v < used && visit_count[v] > total / 2 ? 1 : 2;                      \
        }                                                                                  \
        if (visit_cell != visit_cell_buf) { free(visit_cell); free(visit_count); }         \
        if (outcome == 1) drift_insert_##T(x, y, c);                                       \
    }

DRIFT(f32)
DRIFT(f64)

#define DRIFT_RUN(NAME, T)                                                                 \
    int64_t NAME(int64_t n_lanes, int64_t depth, int64_t G, int64_t d, int64_t cells_per_rep,\
                 int64_t max_burst, int64_t first_burst, int64_t lookahead,                \
                 int64_t member_extra, int64_t speculate,                                  \
                 const int64_t *lane_start, const int64_t *lane_end, const int64_t *queue,  \
                 const int64_t *lane_rep,                                                  \
                 const T *x_geno, const int64_t *x_uid, const int64_t *x_n,                \
                 const double *x_sumf, const double *x_sumbd, const uint8_t *x_dead,       \
                 const int64_t *x_cell, int64_t *evals, int64_t *rejected,                 \
                 int64_t *counts, T *s_geno, T *s_fit, T *s_desc, int64_t *s_uid,          \
                 int64_t *s_n, double *s_sumf, double *s_sumbd,                            \
                 const int64_t *table_state, int64_t req_cap, int64_t *req_uid,            \
                 int64_t *req_k, T *req_geno, int64_t *req_pred, double *req_base,         \
                 int64_t *seen, int64_t seen_mask, int64_t *seen_slot, int64_t *seen_row,  \
                 fetch_callback fetch,                                                     \
                 int64_t *w_order, T *w_geno, int64_t *w_uid, int64_t *w_n,                \
                 double *w_sumf, double *w_sumbd, int64_t optimistic, const int64_t *undo, \
                 int64_t *stats) {                                                         \
        drift_ctx_##T x = {depth, G, d, cells_per_rep, max_burst, first_burst, lookahead,  \
                           member_extra, speculate,                                        \
                           counts, s_geno, s_fit,                                          \
                           s_desc, s_uid, s_n, s_sumf, s_sumbd, table_state, req_cap, 0,   \
                           req_uid, req_k, req_geno, req_pred, req_base,                   \
                           seen, seen_mask, seen_slot, seen_row, fetch,                    \
                           w_order, w_geno, w_uid, w_n,                                    \
                           w_sumf, w_sumbd, x_geno, x_uid, x_n, x_sumbd, x_dead, x_cell,   \
                           queue, 0, 0, 0, evals,                                          \
                           rejected, 0, 0, optimistic, 0, 0, 0,                            \
                           NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL, NULL};    \
        if (optimistic) {                                                                  \
            x.touched = (uint8_t *)undo[0]; x.touched_list = (int64_t *)undo[1];           \
            x.touched_cap = undo[2]; x.b_count = (int64_t *)undo[3];                       \
            x.b_geno = (T *)undo[4]; x.b_fit = (T *)undo[5]; x.b_desc = (T *)undo[6];      \
            x.b_uid = (int64_t *)undo[7]; x.b_n = (int64_t *)undo[8];                      \
            x.b_sumf = (double *)undo[9]; x.b_sumbd = (double *)undo[10];                  \
        }                                                                                  \
        double sumbd[d];                                                                   \
        int64_t *commit_evals = optimistic ? (int64_t *)undo[11] : NULL;                   \
        int64_t *commit_rejected = optimistic ? (int64_t *)undo[12] : NULL;                \
        /* Until its first miss, an optimistic pass is the exact run: what it did is kept  \
         * at each offspring boundary, and the next pass (or the exact run) starts there. */\
        int64_t commit_lane = 0, commit_q = n_lanes ? lane_start[0] : 0;                   \
        for (int64_t lane = 0; lane < n_lanes && !x.failed; lane++) {                      \
            x.rep = lane_rep[lane];                                                        \
            x.queue_end = lane_end[lane];                                                  \
            for (int64_t q = lane_start[lane]; q <= lane_end[lane] && !x.failed; q++) {    \
                if (optimistic && !x.misses) { /* offspring before q (this lane) exact */   \
                    drift_release_##T(&x, 0);                                              \
                    commit_lane = lane; commit_q = q;                                      \
                    commit_evals[x.rep] = evals[x.rep];                                    \
                    commit_rejected[x.rep] = rejected[x.rep];                              \
                }                                                                          \
                if (q == lane_end[lane]) break;                                            \
                int64_t j = queue[q];                                                      \
                x.queue_next = q + 1;                                                      \
                for (int64_t e = 0; e < d; e++) sumbd[e] = x_sumbd[j * d + e];             \
                drift_ind_##T y = {(T *)(x_geno + j * G), x_uid[j], x_n[j], x_sumf[j], sumbd, x_dead[j], -1,\
                                   x_cell[j]};                                             \
                drift_add_##T(&x, &y);                                                     \
            }                                                                              \
        }                                                                                  \
        if (optimistic) { /* requests kept for the caller; the pass undone unless exact */ \
            drift_forget_requests_##T(&x);                                                 \
            stats[0] = x.misses; stats[1] = x.nreq; stats[2] = x.n_touched;                \
            stats[3] = commit_lane; stats[4] = commit_q;                                   \
            drift_release_##T(&x, x.misses > 0 || x.failed);                               \
        }                                                                                  \
        return x.failed;                                                                   \
    }

DRIFT_RUN(adaptive_drift_run_f32, f32)
DRIFT_RUN(adaptive_drift_run_f64, f64)
