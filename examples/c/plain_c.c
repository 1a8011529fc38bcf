/* plain_c: the C ABI from C99, with gmmdet.h alone. Against a running `gmmdet serve --model
 * MODEL --service SERVICE`, it
 *   1. opens MODEL in-process (gmmdet_scorer) and shows an error path (a wrong logit dimension);
 *   2. publishes frame 0 zero-copy (loan, write the rows into shared memory, send) and frame 1
 *      from its own buffers (gmmdet_publisher_publish, one copy); each has a NaN row;
 *   3. reads each frame's verdicts (gmmdet_subscriber_wait) and checks them bit for bit against
 *      the in-process scorer on the same logits and labels (and the per-class values when the
 *      scorer sends them);
 *   4. prints the loss counters and closes everything.
 * Exit status 0 when every verdict matched, 1 otherwise, 2 on a usage error.
 *
 * usage: plain_c SERVICE MODEL */
#define _POSIX_C_SOURCE 200809L

#include <gmmdet/gmmdet.h>

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define FRAME0_ROWS 5u
#define FRAME1_ROWS 3u
#define SECOND_NS 1000000000ull

typedef struct app {
    gmmdet_scorer *scorer;
    gmmdet_subscriber *subscriber;
    gmmdet_publisher *publisher;
    gmmdet_model_info info;
} app;

/* Reports a failed call; returns 1 for the caller to pass on. */
static int failed(const char *call, gmmdet_status status) {
    fprintf(stderr, "plain_c: %s: %s: %s\n", call, gmmdet_status_name(status), gmmdet_last_error());
    return 1;
}

#define TRY(call)                                                                                \
    do {                                                                                         \
        gmmdet_status status_ = (call);                                                          \
        if (status_ < 0) {                                                                       \
            return failed(#call, status_);                                                       \
        }                                                                                        \
    } while (0)

/* Deterministic logits and metas for `n` rows of D = d; row 1 has a NaN (INVALID_INPUT). */
static void fill_frame(float *logits, gmmdet_detection_meta *metas, uint32_t n, uint32_t d,
                       uint32_t classes, uint32_t seed) {
    uint32_t i, j;
    for (i = 0; i < n; ++i) {
        for (j = 0; j < d; ++j) {
            logits[i * d + j] = (float)((i * 31u + j * 17u + seed) % 23u) / 2.0f - 5.0f;
        }
        metas[i].x1 = (float)i;
        metas[i].y1 = 1.0f;
        metas[i].x2 = (float)i + 10.0f;
        metas[i].y2 = 20.0f;
        metas[i].score = 0.5f;
        metas[i].label = classes > 0 ? (i + seed) % classes : 0u;
    }
    if (n > 1) {
        logits[1 * d] = NAN;
    }
}

static void sleep_ms(long ms) {
    struct timespec t;
    t.tv_sec = ms / 1000;
    t.tv_nsec = (ms % 1000) * 1000000L;
    nanosleep(&t, NULL);
}

static uint64_t now_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint64_t)t.tv_sec * SECOND_NS + (uint64_t)t.tv_nsec;
}

/* The scorer's own answer for `n` rows, into records and per_class (n x C). */
static int expected(app *a, const float *logits, const gmmdet_detection_meta *metas, uint32_t n,
                    gmmdet_verdict *records, float *per_class) {
    uint32_t labels[FRAME0_ROWS > FRAME1_ROWS ? FRAME0_ROWS : FRAME1_ROWS];
    uint32_t i;
    for (i = 0; i < n; ++i) {
        labels[i] = metas[i].label;
    }
    TRY(gmmdet_scorer_score(a->scorer, logits, n, a->info.logit_dim, labels, records, n,
                            per_class, (size_t)n * a->info.num_classes));
    return 0;
}

/* Waits for frame `frame_id`'s verdicts and compares them with `want` bit for bit. */
static int check_verdicts(app *a, uint64_t frame_id, uint32_t n, const gmmdet_verdict *want,
                          const float *want_per_class) {
    const uint64_t deadline = now_ns() + 10u * SECOND_NS;
    while (now_ns() < deadline) {
        gmmdet_verdict_view view;
        int same;
        gmmdet_status status = gmmdet_subscriber_wait(a->subscriber, SECOND_NS / 10u, &view);
        if (status < 0) {
            return failed("gmmdet_subscriber_wait", status);
        }
        if (status != GMMDET_OK || view.header->frame_id != frame_id) {
            if (status == GMMDET_OK) {
                TRY(gmmdet_subscriber_release(a->subscriber, &view));
            }
            continue;
        }
        same = view.num_detections == n &&
               (n == 0 || memcmp(view.records, want, n * sizeof *want) == 0) &&
               (view.num_classes == 0 ||
                (view.num_classes == a->info.num_classes &&
                 memcmp(view.per_class, want_per_class,
                        (size_t)n * view.num_classes * sizeof(float)) == 0));
        printf("frame %llu: %u records, %u rejected, %u invalid, %s the in-process scorer\n",
               (unsigned long long)frame_id, view.num_detections, view.header->num_rejected,
               view.header->num_invalid, same ? "bit-identical to" : "DIFFERENT from");
        TRY(gmmdet_subscriber_release(a->subscriber, &view));
        return same ? 0 : 1;
    }
    fprintf(stderr, "plain_c: no verdicts for frame %llu within 10 s\n",
            (unsigned long long)frame_id);
    return 1;
}

/* Frame 0, zero-copy: the rows are written straight into the loaned shared memory. */
static int frame_by_loan(app *a, gmmdet_verdict *want, float *want_per_class) {
    gmmdet_loan loan;
    TRY(gmmdet_publisher_loan(a->publisher, FRAME0_ROWS, &loan));
    fill_frame(loan.logits, loan.metas, loan.num_detections, loan.logit_dim, a->info.num_classes,
               0u);
    if (expected(a, loan.logits, loan.metas, FRAME0_ROWS, want, want_per_class) != 0) {
        gmmdet_publisher_discard(a->publisher, &loan);
        return 1;
    }
    TRY(gmmdet_publisher_send(a->publisher, &loan, 0u, now_ns(), NULL));
    return check_verdicts(a, 0u, FRAME0_ROWS, want, want_per_class);
}

/* Frame 1, from the caller's buffers: one copy into shared memory. */
static int frame_by_copy(app *a, float *logits, gmmdet_verdict *want, float *want_per_class) {
    gmmdet_detection_meta metas[FRAME1_ROWS];
    fill_frame(logits, metas, FRAME1_ROWS, a->info.logit_dim, a->info.num_classes, 5u);
    if (expected(a, logits, metas, FRAME1_ROWS, want, want_per_class) != 0) {
        return 1;
    }
    TRY(gmmdet_publisher_publish(a->publisher, 1u, now_ns(), FRAME1_ROWS, metas, logits,
                                 (size_t)FRAME1_ROWS * a->info.logit_dim, NULL));
    return check_verdicts(a, 1u, FRAME1_ROWS, want, want_per_class);
}

/* A wrong logit dimension is an error code and a message, not a crash. */
static int show_an_error(app *a) {
    float row[1] = {0.0f};
    gmmdet_verdict record;
    gmmdet_status status = gmmdet_scorer_score(a->scorer, row, 1u, a->info.logit_dim + 1u, NULL,
                                               &record, 1u, NULL, 0u);
    if (status >= 0) {
        fprintf(stderr, "plain_c: scoring with D = %u was accepted\n", a->info.logit_dim + 1u);
        return 1;
    }
    printf("a wrong D is refused: %s: %s\n", gmmdet_status_name(status), gmmdet_last_error());
    return 0;
}

/* Opens the three handles and waits until the scorer serves both legs. */
static int open_all(app *a, const char *service, const char *model) {
    uint32_t scorers = 0;
    int tries;
    TRY(gmmdet_scorer_open(model, &a->scorer));
    TRY(gmmdet_scorer_info(a->scorer, &a->info));
    printf("model: D = %u, %u classes, threshold %s, model_id %016llx\n", a->info.logit_dim,
           a->info.num_classes, a->info.has_threshold ? "yes" : "no",
           (unsigned long long)a->info.model_id);
    TRY(gmmdet_subscriber_open(service, NULL, &a->subscriber));
    TRY(gmmdet_publisher_open(service, 7u, a->info.logit_dim, a->info.head, NULL, &a->publisher));
    if (gmmdet_publisher_wait_for_scorer(a->publisher, 10u * SECOND_NS) != GMMDET_OK) {
        fprintf(stderr, "plain_c: no scorer on %s within 10 s\n", service);
        return 1;
    }
    for (tries = 0; tries < 10000 && scorers == 0; ++tries) {
        TRY(gmmdet_subscriber_scorers(a->subscriber, &scorers));
        if (scorers == 0) {
            sleep_ms(1);
        }
    }
    return scorers > 0 ? 0 : 1;
}

static int run(app *a, const char *service, const char *model) {
    gmmdet_verdict want[FRAME0_ROWS];
    gmmdet_loss_counters c;
    float *per_class, *logits;
    int bad;
    if (open_all(a, service, model) != 0 || show_an_error(a) != 0) {
        return 1;
    }
    per_class = malloc(sizeof(float) * FRAME0_ROWS * (a->info.num_classes + 1u));
    logits = malloc(sizeof(float) * FRAME1_ROWS * a->info.logit_dim);
    bad = per_class == NULL || logits == NULL;
    bad = bad || frame_by_loan(a, want, per_class) != 0;
    bad = bad || frame_by_copy(a, logits, want, per_class) != 0;
    free(per_class);
    free(logits);
    if (bad) {
        return 1;
    }
    TRY(gmmdet_subscriber_counters(a->subscriber, &c));
    printf("counters: lost frames %llu, lost batches %llu, scorer restarts %llu, detector "
           "restarts %llu, rejected batches %llu\n",
           (unsigned long long)c.lost_frames, (unsigned long long)c.lost_batches,
           (unsigned long long)c.scorer_restarts, (unsigned long long)c.detector_restarts,
           (unsigned long long)c.rejected_batches);
    return 0;
}

int main(int argc, char **argv) {
    app a = {NULL, NULL, NULL, {0u, 0u, 0u, 0u, 0.0f, 0u, 0u}};
    int code;
    uint32_t abi = gmmdet_abi_version();
    if (argc != 3) {
        fprintf(stderr, "usage: plain_c SERVICE MODEL\n");
        return 2;
    }
    if (!GMMDET_ABI_COMPATIBLE(abi)) {
        fprintf(stderr, "plain_c: libgmmdet_c has ABI %u.%u, this program needs %u.%u or later\n",
                abi >> 16, abi & 0xffffu, GMMDET_ABI_VERSION_MAJOR, GMMDET_ABI_VERSION_MINOR);
        return 1;
    }
    printf("libgmmdet_c %s, ABI %u.%u, schema %u\n", gmmdet_version_string(), abi >> 16,
           abi & 0xffffu, gmmdet_schema_version());
    code = run(&a, argv[1], argv[2]);
    /* Closing NULL is GMMDET_OK, so every path closes all three. */
    gmmdet_publisher_close(&a.publisher);
    gmmdet_subscriber_close(&a.subscriber);
    gmmdet_scorer_close(&a.scorer);
    return code;
}
