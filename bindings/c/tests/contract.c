/* contract.c: every promise of gmmdet.h that a bad caller can test, asserted from C99.
 *
 *   contract checks MODEL SERVICE VERSION
 *       MODEL: a model file of logit dimension 7 (the scikit-learn fixture); SERVICE: a service on
 *       which `gmmdet serve --model MODEL` is running; VERSION: the package version the library
 *       must report. Asserts each bad-argument case with its exact status code and a message
 *       that names the problem, the thread and signal rules, loan and view tokens and limits,
 *       the version calls. Exits 0 when every check passed, 1 otherwise (each failure printed).
 *   contract score MODEL LOGITS N [--labels LABELS] [--per-class] OUT
 *       Scores N rows of little-endian f32 logits (the model's D per row) in-process with
 *       gmmdet_scorer_score, labels (N little-endian u32) if given, and writes one line per row:
 *       the bits of max_log_likelihood in hex, best_class, predicted_class, flags, then the bits
 *       of each per-class value in hex (with --per-class). Hex bits keep every f32 exactly,
 *       NaN payloads and signed infinities included.
 *
 * Built with -std=c99 -Wall -Wextra -Werror -pedantic; pthreads for the thread rules. */
#define _POSIX_C_SOURCE 200809L

#include <gmmdet/gmmdet.h>

#include <ctype.h>
#include <errno.h>
#include <inttypes.h>
#include <poll.h>
#include <pthread.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#define DIM 7u          /* the fixture model's logit dimension */
#define SECOND 1000000000ull

static int failures;
static int checks;

/* ---- Checking ------------------------------------------------------------------------- */

/* True when `text` contains `word`, ignoring case. */
static int contains_word(const char *text, const char *word) {
    size_t n = strlen(word);
    for (; *text; text++) {
        size_t i = 0;
        while (i < n && text[i] && tolower((unsigned char)text[i]) == tolower((unsigned char)word[i]))
            i++;
        if (i == n)
            return 1;
    }
    return n == 0;
}

static void fail(int line, const char *what, const char *detail) {
    failures++;
    fprintf(stderr, "contract.c:%d: FAILED %s: %s\n", line, what, detail);
}

/* A call's status must be `want`. After an error, gmmdet_last_error() must be non-empty and
 * contain `word` (what names the problem); after GMMDET_OK it must be "". */
static void expect_status(int line, const char *call, gmmdet_status got, gmmdet_status want,
                          const char *word) {
    const char *msg = gmmdet_last_error();
    char detail[1024];
    checks++;
    if (msg == NULL) {
        fail(line, call, "gmmdet_last_error() returned NULL");
        return;
    }
    if (got != want) {
        snprintf(detail, sizeof detail, "returned %s (%d), expected %s; last error \"%s\"",
                 gmmdet_status_name(got), (int)got, gmmdet_status_name(want), msg);
        fail(line, call, detail);
    } else if (want < 0 && (msg[0] == '\0' || !contains_word(msg, word))) {
        snprintf(detail, sizeof detail, "%s with last error \"%s\", which does not name \"%s\"",
                 gmmdet_status_name(got), msg, word);
        fail(line, call, detail);
    } else if (want == GMMDET_OK && msg[0] != '\0') {
        snprintf(detail, sizeof detail, "GMMDET_OK but last error is \"%s\", not \"\"", msg);
        fail(line, call, detail);
    }
}

#define EXPECT(call, want, word) expect_status(__LINE__, #call, (call), (want), (word))
#define EXPECT_OK(call) expect_status(__LINE__, #call, (call), GMMDET_OK, "")

static void expect_true(int line, const char *what, int ok) {
    checks++;
    if (!ok)
        fail(line, what, "false");
}

#define CHECK(cond) expect_true(__LINE__, #cond, (cond))

static void sleep_ms(long ms) {
    struct timespec t;
    t.tv_sec = ms / 1000;
    t.tv_nsec = (ms % 1000) * 1000000L;
    while (nanosleep(&t, &t) != 0 && errno == EINTR) {
    }
}

/* ---- Versions and status names -------------------------------------------------------- */

static void check_versions(const char *version) {
    CHECK(gmmdet_abi_version() == GMMDET_ABI_VERSION);
    CHECK(GMMDET_ABI_COMPATIBLE(gmmdet_abi_version()));
    CHECK(!GMMDET_ABI_COMPATIBLE(gmmdet_abi_version() + (1u << 16)));
    CHECK(!GMMDET_ABI_COMPATIBLE(((GMMDET_ABI_VERSION_MAJOR - 1u) << 16) | 0xffffu));
    CHECK(gmmdet_schema_version() == GMMDET_SCHEMA_VERSION);
    CHECK(gmmdet_version_string() != NULL && strcmp(gmmdet_version_string(), version) == 0);
}

static void check_status_names(void) {
    static const struct {
        gmmdet_status code;
        const char *name;
    } names[] = {
        {GMMDET_OK, "GMMDET_OK"},
        {GMMDET_TIMEOUT, "GMMDET_TIMEOUT"},
        {GMMDET_INTERRUPTED, "GMMDET_INTERRUPTED"},
        {GMMDET_ERR_NULL, "GMMDET_ERR_NULL"},
        {GMMDET_ERR_ARGUMENT, "GMMDET_ERR_ARGUMENT"},
        {GMMDET_ERR_SIZE, "GMMDET_ERR_SIZE"},
        {GMMDET_ERR_HANDLE, "GMMDET_ERR_HANDLE"},
        {GMMDET_ERR_THREAD, "GMMDET_ERR_THREAD"},
        {GMMDET_ERR_LIMIT, "GMMDET_ERR_LIMIT"},
        {GMMDET_ERR_TRANSPORT, "GMMDET_ERR_TRANSPORT"},
        {GMMDET_ERR_MODEL, "GMMDET_ERR_MODEL"},
        {GMMDET_ERR_PANIC, "GMMDET_ERR_PANIC"},
        {GMMDET_ERR_VERSION, "GMMDET_ERR_VERSION"},
        {3, "unknown status"},
        {-11, "unknown status"},
        {INT32_MIN, "unknown status"},
        {INT32_MAX, "unknown status"},
    };
    size_t i;
    for (i = 0; i < sizeof names / sizeof names[0]; i++) {
        const char *got = gmmdet_status_name(names[i].code);
        checks++;
        if (got == NULL || strcmp(got, names[i].name) != 0) {
            char detail[256];
            snprintf(detail, sizeof detail, "status %d: got \"%s\", expected \"%s\"",
                     (int)names[i].code, got ? got : "(NULL)", names[i].name);
            fail(__LINE__, "gmmdet_status_name", detail);
        }
    }
    gmmdet_qos q;
    EXPECT_OK(gmmdet_qos_default(&q));
    CHECK(gmmdet_last_error()[0] == '\0');
    EXPECT(gmmdet_qos_default(NULL), GMMDET_ERR_NULL, "out");
}

/* ---- QoS and service names ------------------------------------------------------------ */

/* Each field of the QoS out of its range, one at a time, for both kinds of port. */
static void check_qos_ranges(const char *service) {
    static const struct {
        int field;
        uint32_t value;
        const char *word;
    } bad[] = {
        {0, 0, "max detectors"},           {0, 49, "max detectors"},
        {1, 0, "max verdict subscribers"}, {1, 49, "max verdict subscribers"},
        {2, 0, "buffer"},                  {2, 257, "buffer"},
        {3, 0, "max nodes"},               {3, UINT32_MAX, "max nodes"},
    };
    size_t i;
    for (i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        gmmdet_qos q;
        gmmdet_publisher *p = NULL;
        gmmdet_subscriber *s = NULL;
        uint32_t *f[4];
        gmmdet_qos_default(&q);
        f[0] = &q.max_detectors;
        f[1] = &q.max_verdict_subscribers;
        f[2] = &q.buffer;
        f[3] = &q.max_nodes;
        *f[bad[i].field] = bad[i].value;
        EXPECT(gmmdet_publisher_open(service, 1, DIM, GMMDET_HEAD_SOFTMAX, &q, &p),
               GMMDET_ERR_ARGUMENT, bad[i].word);
        CHECK(p == NULL);
        EXPECT(gmmdet_subscriber_open(service, &q, &s), GMMDET_ERR_ARGUMENT, bad[i].word);
        CHECK(s == NULL);
    }
}

static void check_service_names(void) {
    char long_name[400];
    const char *bad[4];
    size_t i;
    memset(long_name, 'a', sizeof long_name - 1);
    long_name[sizeof long_name - 1] = '\0';
    bad[0] = "";
    bad[1] = long_name;
    bad[2] = "iox2://gmmdet";
    bad[3] = "gmmdet-\xff\xfe-not-utf8";
    for (i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        gmmdet_publisher *p = NULL;
        gmmdet_subscriber *s = NULL;
        EXPECT(gmmdet_publisher_open(bad[i], 1, DIM, GMMDET_HEAD_SOFTMAX, NULL, &p),
               GMMDET_ERR_ARGUMENT, "service");
        CHECK(p == NULL);
        EXPECT(gmmdet_subscriber_open(bad[i], NULL, &s), GMMDET_ERR_ARGUMENT, "service");
        CHECK(s == NULL);
    }
}

/* ---- Publisher ------------------------------------------------------------------------ */

static void check_publisher_open(const char *service) {
    gmmdet_publisher *p = NULL;
    EXPECT(gmmdet_publisher_open(NULL, 1, DIM, GMMDET_HEAD_SOFTMAX, NULL, &p), GMMDET_ERR_NULL,
           "service");
    EXPECT(gmmdet_publisher_open(service, 1, DIM, GMMDET_HEAD_SOFTMAX, NULL, NULL),
           GMMDET_ERR_NULL, "out");
    EXPECT(gmmdet_publisher_open(service, 1, DIM, 2u, NULL, &p), GMMDET_ERR_ARGUMENT, "head");
    EXPECT(gmmdet_publisher_open(service, 1, DIM, UINT32_MAX, NULL, &p), GMMDET_ERR_ARGUMENT,
           "head");
    EXPECT(gmmdet_publisher_open(service, 1, 0, GMMDET_HEAD_SOFTMAX, NULL, &p),
           GMMDET_ERR_ARGUMENT, "logit_dim");
    /* A dimension whose frames could not be sized: refused at the open, not at a loan. */
    EXPECT(gmmdet_publisher_open(service, 1, UINT32_MAX, GMMDET_HEAD_SOFTMAX, NULL, &p),
           GMMDET_ERR_ARGUMENT, "logit_dim");
    CHECK(p == NULL);
}

/* A publisher with no scorer on its service: NULLs, sizes, counts, the copy path. */
static void check_publisher_arguments(gmmdet_publisher *p) {
    gmmdet_detection_meta metas[2];
    float logits[2 * DIM];
    uint32_t n = 99;
    gmmdet_loan loan;
    memset(metas, 0, sizeof metas);
    memset(logits, 0, sizeof logits);
    EXPECT(gmmdet_publisher_loan(NULL, 1, &loan), GMMDET_ERR_NULL, "publisher");
    EXPECT(gmmdet_publisher_loan(p, 1, NULL), GMMDET_ERR_NULL, "out");
    EXPECT(gmmdet_publisher_loan(p, GMMDET_MAX_DETECTIONS + 1, &loan), GMMDET_ERR_ARGUMENT,
           "num_detections");
    EXPECT(gmmdet_publisher_loan(p, UINT32_MAX, &loan), GMMDET_ERR_ARGUMENT, "num_detections");
    EXPECT(gmmdet_publisher_send(NULL, &loan, 0, 0, NULL), GMMDET_ERR_NULL, "publisher");
    EXPECT(gmmdet_publisher_send(p, NULL, 0, 0, NULL), GMMDET_ERR_NULL, "loan");
    EXPECT(gmmdet_publisher_discard(NULL, &loan), GMMDET_ERR_NULL, "publisher");
    EXPECT(gmmdet_publisher_discard(p, NULL), GMMDET_ERR_NULL, "loan");
    EXPECT(gmmdet_publisher_publish(NULL, 0, 0, 1, metas, logits, DIM, NULL), GMMDET_ERR_NULL,
           "publisher");
    EXPECT(gmmdet_publisher_publish(p, 0, 0, 1, NULL, logits, DIM, NULL), GMMDET_ERR_NULL,
           "metas");
    EXPECT(gmmdet_publisher_publish(p, 0, 0, 1, metas, NULL, DIM, NULL), GMMDET_ERR_NULL,
           "logits");
    EXPECT(gmmdet_publisher_publish(p, 0, 0, 1, metas, logits, DIM - 1, NULL), GMMDET_ERR_SIZE,
           "logits_len");
    EXPECT(gmmdet_publisher_publish(p, 0, 0, 1, metas, logits, 2 * DIM, NULL), GMMDET_ERR_SIZE,
           "logits_len");
    EXPECT(gmmdet_publisher_publish(p, 0, 0, 2, metas, logits, DIM, NULL), GMMDET_ERR_SIZE,
           "logits_len");
    /* Too many detections, with a length that agrees: the count itself is refused (the
     * buffers are small, so reading them would crash). */
    EXPECT(gmmdet_publisher_publish(p, 0, 0, GMMDET_MAX_DETECTIONS + 1, metas, logits,
                                    (size_t)(GMMDET_MAX_DETECTIONS + 1) * DIM, NULL),
           GMMDET_ERR_ARGUMENT, "num_detections");
    /* The documented NULLs of an empty frame are fine; nobody subscribes here. */
    EXPECT_OK(gmmdet_publisher_publish(p, 0, 0, 0, NULL, NULL, 0, &n));
    CHECK(n == 0);
    EXPECT_OK(gmmdet_publisher_publish(p, 1, 0, 2, metas, logits, 2 * DIM, NULL));
    EXPECT(gmmdet_publisher_scorers(NULL, &n), GMMDET_ERR_NULL, "publisher");
    EXPECT(gmmdet_publisher_scorers(p, NULL), GMMDET_ERR_NULL, "out");
    EXPECT_OK(gmmdet_publisher_scorers(p, &n));
    CHECK(n == 0);
    EXPECT(gmmdet_publisher_wait_for_scorer(NULL, 0), GMMDET_ERR_NULL, "publisher");
    EXPECT(gmmdet_publisher_wait_for_scorer(p, 0), GMMDET_TIMEOUT, "");
    EXPECT(gmmdet_publisher_wait_for_scorer(p, 20000000ull), GMMDET_TIMEOUT, "");
}

/* Two loans at most; sent, discarded or copied tokens are no longer the publisher's. */
static void check_loan_tokens(gmmdet_publisher *p, gmmdet_publisher *other) {
    gmmdet_loan a, b, c, copy, zero, foreign, foreign_copy;
    memset(&zero, 0, sizeof zero);
    EXPECT_OK(gmmdet_publisher_loan(p, 3, &a));
    CHECK(a.num_detections == 3 && a.logit_dim == DIM && a.metas != NULL && a.logits != NULL);
    memset(a.metas, 0, 3 * sizeof *a.metas);
    memset(a.logits, 0, 3 * DIM * sizeof *a.logits);
    EXPECT_OK(gmmdet_publisher_loan(p, 0, &b));
    CHECK(b.num_detections == 0 && b.metas == NULL && b.logits == NULL);
    CHECK(a.token != b.token);
    EXPECT(gmmdet_publisher_loan(p, 1, &c), GMMDET_ERR_LIMIT, "loan");
    copy = a;
    EXPECT_OK(gmmdet_publisher_send(p, &a, 10, 0, NULL));
    CHECK(memcmp(&a, &zero, sizeof a) == 0);
    /* A token that names no loan of this publisher leaves *loan as it was: there is no loan to
     * consume, and it may be another publisher's, still live. */
    foreign_copy = copy;
    EXPECT(gmmdet_publisher_send(p, &copy, 11, 0, NULL), GMMDET_ERR_HANDLE, "loan");
    CHECK(memcmp(&copy, &foreign_copy, sizeof copy) == 0);
    EXPECT(gmmdet_publisher_discard(p, &copy), GMMDET_ERR_HANDLE, "loan");
    EXPECT(gmmdet_publisher_send(p, &a, 11, 0, NULL), GMMDET_ERR_HANDLE, "loan");
    copy = b;
    EXPECT_OK(gmmdet_publisher_discard(p, &b));
    CHECK(memcmp(&b, &zero, sizeof b) == 0);
    EXPECT(gmmdet_publisher_discard(p, &copy), GMMDET_ERR_HANDLE, "loan");
    copy = zero;
    EXPECT(gmmdet_publisher_discard(p, &copy), GMMDET_ERR_HANDLE, "loan");
    /* A loan of another publisher stays that publisher's. */
    EXPECT_OK(gmmdet_publisher_loan(other, 1, &foreign));
    foreign_copy = foreign;
    EXPECT(gmmdet_publisher_send(p, &foreign, 12, 0, NULL), GMMDET_ERR_HANDLE, "loan");
    CHECK(memcmp(&foreign, &foreign_copy, sizeof foreign) == 0);
    EXPECT(gmmdet_publisher_discard(p, &foreign), GMMDET_ERR_HANDLE, "loan");
    EXPECT_OK(gmmdet_publisher_send(other, &foreign, 12, 0, NULL));
    CHECK(memcmp(&foreign, &zero, sizeof foreign) == 0);
    /* A made-up token, with pointers that look plausible. */
    EXPECT_OK(gmmdet_publisher_loan(p, 1, &a));
    copy = a;
    copy.token ^= 0x5a5a5a5a5a5a5a5aull;
    EXPECT(gmmdet_publisher_send(p, &copy, 13, 0, NULL), GMMDET_ERR_HANDLE, "loan");
    /* The limit counts outstanding loans: after a send and a discard, two again. */
    EXPECT_OK(gmmdet_publisher_loan(p, 1, &b));
    EXPECT(gmmdet_publisher_loan(p, 1, &c), GMMDET_ERR_LIMIT, "loan");
    EXPECT_OK(gmmdet_publisher_discard(p, &a));
    EXPECT_OK(gmmdet_publisher_discard(p, &b));
    /* Closing discards unsent loans: one left outstanding here. */
    EXPECT_OK(gmmdet_publisher_loan(p, 2, &a));
}

/* ---- Subscriber ----------------------------------------------------------------------- */

static void check_subscriber_arguments(const char *service) {
    gmmdet_subscriber *s = NULL;
    gmmdet_verdict_view v, zero;
    gmmdet_loss_counters c;
    uint32_t n = 99;
    memset(&zero, 0, sizeof zero);
    EXPECT(gmmdet_subscriber_open(NULL, NULL, &s), GMMDET_ERR_NULL, "service");
    EXPECT(gmmdet_subscriber_open(service, NULL, NULL), GMMDET_ERR_NULL, "out");
    EXPECT_OK(gmmdet_subscriber_open(service, NULL, &s));
    EXPECT(gmmdet_subscriber_wait(NULL, 0, &v), GMMDET_ERR_NULL, "subscriber");
    EXPECT(gmmdet_subscriber_wait(s, 0, NULL), GMMDET_ERR_NULL, "out");
    EXPECT(gmmdet_subscriber_wait(s, 0, &v), GMMDET_TIMEOUT, "");
    EXPECT(gmmdet_subscriber_wait(s, 20000000ull, &v), GMMDET_TIMEOUT, "");
    EXPECT(gmmdet_subscriber_release(NULL, &v), GMMDET_ERR_NULL, "subscriber");
    EXPECT(gmmdet_subscriber_release(s, NULL), GMMDET_ERR_NULL, "view");
    v = zero;
    EXPECT(gmmdet_subscriber_release(s, &v), GMMDET_ERR_HANDLE, "view");
    EXPECT(gmmdet_subscriber_counters(NULL, &c), GMMDET_ERR_NULL, "subscriber");
    EXPECT(gmmdet_subscriber_counters(s, NULL), GMMDET_ERR_NULL, "out");
    EXPECT_OK(gmmdet_subscriber_counters(s, &c));
    CHECK(c.lost_frames == 0 && c.lost_batches == 0 && c.rejected_batches == 0);
    EXPECT(gmmdet_subscriber_scorers(NULL, &n), GMMDET_ERR_NULL, "subscriber");
    EXPECT(gmmdet_subscriber_scorers(s, NULL), GMMDET_ERR_NULL, "out");
    EXPECT_OK(gmmdet_subscriber_scorers(s, &n));
    CHECK(n == 0);
    EXPECT_OK(gmmdet_subscriber_close(&s));
    CHECK(s == NULL);
}

/* One frame of `n` detections with the fixture's dimension, published by copy. */
static void publish_frame(gmmdet_publisher *p, uint64_t frame_id, uint32_t n) {
    gmmdet_detection_meta metas[4];
    float logits[4 * DIM];
    uint32_t i, reached = 0;
    for (i = 0; i < 4 * DIM; i++)
        logits[i] = (i % DIM == (i / DIM) % (DIM - 1)) ? 5.0f : -5.0f;
    for (i = 0; i < 4; i++) {
        metas[i].x1 = metas[i].y1 = 0.0f;
        metas[i].x2 = metas[i].y2 = 10.0f;
        metas[i].score = 0.9f;
        metas[i].label = i % (DIM - 1);
    }
    EXPECT_OK(gmmdet_publisher_publish(p, frame_id, frame_id, n, metas, logits, (size_t)n * DIM,
                                       &reached));
    CHECK(reached == 1);
}

/* Waits for the verdicts of `frame_id` (up to 10 s), checking the view's shape. */
static gmmdet_status next_view(gmmdet_subscriber *s, uint64_t frame_id, uint32_t n,
                               gmmdet_verdict_view *v) {
    gmmdet_status st = gmmdet_subscriber_wait(s, 10 * SECOND, v);
    EXPECT(st, GMMDET_OK, "");
    if (st != GMMDET_OK)
        return st;
    CHECK(v->header != NULL && v->header->frame_id == frame_id);
    CHECK(v->num_detections == n && v->header->num_detections == n);
    CHECK(v->header->schema_version == GMMDET_SCHEMA_VERSION && v->header->batch_flags == 0);
    CHECK(n == 0 ? v->records == NULL : v->records != NULL);
    CHECK(v->num_classes == 0 && v->per_class == NULL);
    return st;
}

/* Against a running scorer: two views at most; released and copied tokens are stale. */
static void check_view_tokens(gmmdet_publisher *p, gmmdet_subscriber *s, gmmdet_subscriber *other) {
    gmmdet_verdict_view a, b, c, copy, foreign;
    gmmdet_loss_counters counters;
    publish_frame(p, 100, 2);
    publish_frame(p, 101, 0);
    publish_frame(p, 102, 1);
    if (next_view(s, 100, 2, &a) || next_view(s, 101, 0, &b))
        return;
    CHECK(a.records[0].predicted_class == 0 && a.records[1].predicted_class == 1);
    CHECK(a.token != b.token);
    EXPECT(gmmdet_subscriber_wait(s, SECOND, &c), GMMDET_ERR_LIMIT, "view");
    copy = a;
    EXPECT_OK(gmmdet_subscriber_release(s, &a));
    CHECK(a.header == NULL && a.records == NULL && a.token == 0);
    EXPECT(gmmdet_subscriber_release(s, &copy), GMMDET_ERR_HANDLE, "view");
    EXPECT(gmmdet_subscriber_release(s, &a), GMMDET_ERR_HANDLE, "view");
    /* The other subscriber got the same batches: its views are not this one's. */
    if (next_view(other, 100, 2, &foreign))
        return;
    copy = foreign;
    EXPECT(gmmdet_subscriber_release(s, &foreign), GMMDET_ERR_HANDLE, "view");
    EXPECT_OK(gmmdet_subscriber_release(other, &copy));
    if (next_view(s, 102, 1, &c))
        return;
    EXPECT_OK(gmmdet_subscriber_release(s, &b));
    EXPECT_OK(gmmdet_subscriber_release(s, &c));
    EXPECT_OK(gmmdet_subscriber_counters(s, &counters));
    CHECK(counters.lost_frames == 0 && counters.lost_batches == 0);
    CHECK(counters.rejected_batches == 0 && counters.scorer_restarts == 0);
    /* Closing releases views: one held here. */
    publish_frame(p, 103, 1);
    next_view(s, 103, 1, &a);
}

/* Whether `fd` is readable within `ms` milliseconds. */
static int readable(int fd, int ms) {
    struct pollfd pfd;
    pfd.fd = fd;
    pfd.events = POLLIN;
    pfd.revents = 0;
    return poll(&pfd, 1, ms) == 1 && (pfd.revents & POLLIN) != 0;
}

/* An event loop's use: the descriptor is readable exactly while a batch waits, and quiet once
 * the wake-ups are cleared and the batches taken. */
static void check_event_loop(const char *service) {
    gmmdet_publisher *p = NULL;
    gmmdet_subscriber *s = NULL;
    gmmdet_verdict_view v;
    int fd = -1;
    EXPECT_OK(gmmdet_subscriber_open(service, NULL, &s));
    EXPECT_OK(gmmdet_publisher_open(service, 9, DIM, GMMDET_HEAD_SOFTMAX, NULL, &p));
    if (!p || !s)
        return;
    EXPECT_OK(gmmdet_publisher_wait_for_scorer(p, 10 * SECOND));
    EXPECT(gmmdet_subscriber_fd(NULL, &fd), GMMDET_ERR_NULL, "subscriber");
    EXPECT(gmmdet_subscriber_fd(s, NULL), GMMDET_ERR_NULL, "out");
    EXPECT(gmmdet_subscriber_clear_wakeups(NULL), GMMDET_ERR_NULL, "subscriber");
    EXPECT_OK(gmmdet_subscriber_fd(s, &fd));
    CHECK(fd >= 0);
    CHECK(!readable(fd, 50));
    publish_frame(p, 0, 3);
    CHECK(readable(fd, 10000));
    EXPECT_OK(gmmdet_subscriber_clear_wakeups(s));
    if (next_view(s, 0, 3, &v) == GMMDET_OK)
        EXPECT_OK(gmmdet_subscriber_release(s, &v));
    EXPECT(gmmdet_subscriber_wait(s, 0, &v), GMMDET_TIMEOUT, "");
    CHECK(!readable(fd, 50));
    EXPECT_OK(gmmdet_publisher_close(&p));
    EXPECT_OK(gmmdet_subscriber_close(&s));
}

/* A subscriber asking for a deeper queue than the running scorer created: the QoS does not
 * match the service. */
static void check_qos_mismatch(const char *service) {
    gmmdet_qos q;
    gmmdet_subscriber *s = NULL;
    gmmdet_qos_default(&q);
    q.buffer = 64;
    EXPECT(gmmdet_subscriber_open(service, &q, &s), GMMDET_ERR_TRANSPORT, "buffer");
    CHECK(s == NULL);
}

/* ---- Closed handles ------------------------------------------------------------------- */

static void check_closed_handles(const char *service) {
    gmmdet_publisher *p = NULL;
    gmmdet_subscriber *s = NULL;
    gmmdet_loan loan;
    gmmdet_verdict_view v;
    uint32_t n;
    EXPECT_OK(gmmdet_publisher_open(service, 2, DIM, GMMDET_HEAD_SIGMOID, NULL, &p));
    EXPECT_OK(gmmdet_subscriber_open(service, NULL, &s));
    CHECK(p != NULL && s != NULL);
    EXPECT_OK(gmmdet_publisher_close(&p));
    EXPECT_OK(gmmdet_subscriber_close(&s));
    CHECK(p == NULL && s == NULL);
    EXPECT(gmmdet_publisher_loan(p, 1, &loan), GMMDET_ERR_NULL, "publisher");
    EXPECT(gmmdet_publisher_scorers(p, &n), GMMDET_ERR_NULL, "publisher");
    EXPECT(gmmdet_subscriber_wait(s, 0, &v), GMMDET_ERR_NULL, "subscriber");
    EXPECT_OK(gmmdet_publisher_close(&p));
    EXPECT_OK(gmmdet_subscriber_close(&s));
    EXPECT(gmmdet_publisher_close(NULL), GMMDET_ERR_NULL, "publisher");
    EXPECT(gmmdet_subscriber_close(NULL), GMMDET_ERR_NULL, "subscriber");
}

/* A live handle of one kind passed as another, and memory that is no handle at all: refused
 * by kind (each handle is a heap object whose first word says what it is). */
static void check_wrong_kinds(const char *service, const char *model) {
    gmmdet_publisher *p = NULL;
    gmmdet_subscriber *s = NULL;
    gmmdet_scorer *sc = NULL;
    gmmdet_loan loan;
    gmmdet_verdict_view v;
    gmmdet_model_info info;
    uint32_t n;
    uint64_t not_a_handle[16];
    memset(not_a_handle, 0, sizeof not_a_handle);
    EXPECT_OK(gmmdet_publisher_open(service, 8, DIM, GMMDET_HEAD_SOFTMAX, NULL, &p));
    EXPECT_OK(gmmdet_subscriber_open(service, NULL, &s));
    EXPECT_OK(gmmdet_scorer_open(model, &sc));
    if (!p || !s || !sc)
        return;
    EXPECT(gmmdet_publisher_loan((gmmdet_publisher *)(void *)s, 1, &loan), GMMDET_ERR_HANDLE,
           "publisher");
    EXPECT(gmmdet_publisher_scorers((gmmdet_publisher *)(void *)sc, &n), GMMDET_ERR_HANDLE,
           "publisher");
    EXPECT(gmmdet_subscriber_wait((gmmdet_subscriber *)(void *)p, 0, &v), GMMDET_ERR_HANDLE,
           "subscriber");
    EXPECT(gmmdet_scorer_info((gmmdet_scorer *)(void *)p, &info), GMMDET_ERR_HANDLE, "scorer");
    EXPECT(gmmdet_scorer_info((gmmdet_scorer *)(void *)not_a_handle, &info), GMMDET_ERR_HANDLE,
           "scorer");
    EXPECT(gmmdet_subscriber_scorers((gmmdet_subscriber *)(void *)((char *)not_a_handle + 1), &n),
           GMMDET_ERR_HANDLE, "subscriber");
    EXPECT(gmmdet_publisher_close((gmmdet_publisher **)(void *)&s), GMMDET_ERR_HANDLE, "publisher");
    CHECK(s != NULL);
    EXPECT_OK(gmmdet_publisher_close(&p));
    EXPECT_OK(gmmdet_subscriber_close(&s));
    EXPECT_OK(gmmdet_scorer_close(&sc));
}

/* ---- Threads -------------------------------------------------------------------------- */

struct ports {
    gmmdet_publisher *publisher;
    gmmdet_subscriber *subscriber;
};

/* Runs on another thread than the one that opened the ports: every call is GMMDET_ERR_THREAD,
 * close included (the handle stays as it was). */
static void *foreign_port_calls(void *arg) {
    struct ports *ports = arg;
    gmmdet_publisher *p = ports->publisher;
    gmmdet_subscriber *s = ports->subscriber;
    gmmdet_loan loan;
    gmmdet_verdict_view v;
    gmmdet_loss_counters c;
    gmmdet_qos q;
    uint32_t n;
    memset(&loan, 0, sizeof loan);
    memset(&v, 0, sizeof v);
    EXPECT(gmmdet_publisher_loan(p, 1, &loan), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_publisher_send(p, &loan, 0, 0, NULL), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_publisher_discard(p, &loan), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_publisher_publish(p, 0, 0, 0, NULL, NULL, 0, NULL), GMMDET_ERR_THREAD,
           "thread");
    EXPECT(gmmdet_publisher_scorers(p, &n), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_publisher_wait_for_scorer(p, 0), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_publisher_close(&ports->publisher), GMMDET_ERR_THREAD, "thread");
    CHECK(ports->publisher == p);
    EXPECT(gmmdet_subscriber_wait(s, 0, &v), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_subscriber_release(s, &v), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_subscriber_counters(s, &c), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_subscriber_scorers(s, &n), GMMDET_ERR_THREAD, "thread");
    EXPECT(gmmdet_subscriber_close(&ports->subscriber), GMMDET_ERR_THREAD, "thread");
    CHECK(ports->subscriber == s);
    /* gmmdet_last_error is per thread: a success here clears only this thread's. */
    EXPECT_OK(gmmdet_qos_default(&q));
    return NULL;
}

static void check_port_threads(const char *service) {
    struct ports ports;
    pthread_t t;
    uint32_t n;
    ports.publisher = NULL;
    ports.subscriber = NULL;
    EXPECT_OK(gmmdet_publisher_open(service, 3, DIM, GMMDET_HEAD_SOFTMAX, NULL, &ports.publisher));
    EXPECT_OK(gmmdet_subscriber_open(service, NULL, &ports.subscriber));
    /* An error on this thread, which the other thread's calls must not touch. */
    EXPECT(gmmdet_publisher_loan(ports.publisher, 1, NULL), GMMDET_ERR_NULL, "out");
    CHECK(pthread_create(&t, NULL, foreign_port_calls, &ports) == 0);
    CHECK(pthread_join(t, NULL) == 0);
    checks++;
    if (gmmdet_last_error()[0] == '\0')
        fail(__LINE__, "gmmdet_last_error", "another thread's calls cleared this thread's error");
    EXPECT_OK(gmmdet_publisher_scorers(ports.publisher, &n));
    EXPECT_OK(gmmdet_publisher_close(&ports.publisher));
    EXPECT_OK(gmmdet_subscriber_close(&ports.subscriber));
}

/* ---- Signals -------------------------------------------------------------------------- */

static void host_handler(int sig) {
    (void)sig;
}

static const int watched[] = {SIGINT, SIGTERM, SIGHUP, SIGQUIT, SIGUSR1, SIGUSR2};
#define WATCHED (sizeof watched / sizeof watched[0])

static int same_action(const struct sigaction *a, const struct sigaction *b) {
    int s;
    if (a->sa_handler != b->sa_handler || a->sa_flags != b->sa_flags)
        return 0;
    for (s = 1; s < 32; s++)
        if (sigismember(&a->sa_mask, s) != sigismember(&b->sa_mask, s))
            return 0;
    return 1;
}

/* The host's dispositions: its own handler for SIGINT and SIGUSR1 (no SA_RESTART, so a
 * blocking call is interrupted), the default for the rest. */
static void install_host_handlers(struct sigaction *saved) {
    struct sigaction sa;
    size_t i;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = host_handler;
    sigemptyset(&sa.sa_mask);
    sigaddset(&sa.sa_mask, SIGHUP);
    CHECK(sigaction(SIGINT, &sa, NULL) == 0);
    CHECK(sigaction(SIGUSR1, &sa, NULL) == 0);
    for (i = 0; i < WATCHED; i++)
        CHECK(sigaction(watched[i], NULL, &saved[i]) == 0);
}

static void expect_dispositions(int line, const char *when, const struct sigaction *saved) {
    size_t i;
    for (i = 0; i < WATCHED; i++) {
        struct sigaction now;
        checks++;
        if (sigaction(watched[i], NULL, &now) != 0 || !same_action(&now, &saved[i])) {
            char detail[128];
            snprintf(detail, sizeof detail, "signal %d's disposition changed %s", watched[i], when);
            fail(line, "the host keeps its signals", detail);
        }
    }
}

struct pinger {
    pthread_t target;
    pthread_mutex_t lock;
    int done;
};

/* Sends SIGUSR1 to the waiting thread every 50 ms until it is done waiting. */
static void *ping(void *arg) {
    struct pinger *pg = arg;
    for (;;) {
        int done;
        sleep_ms(50);
        pthread_mutex_lock(&pg->lock);
        done = pg->done;
        pthread_mutex_unlock(&pg->lock);
        if (done)
            return NULL;
        pthread_kill(pg->target, SIGUSR1);
    }
}

/* A subscriber's wait cut short by the host's signal returns GMMDET_INTERRUPTED. */
static void check_interrupted_wait(gmmdet_subscriber *s) {
    struct pinger pg;
    pthread_t t;
    gmmdet_verdict_view v;
    struct timespec t0, t1;
    gmmdet_status st;
    pg.target = pthread_self();
    pg.done = 0;
    pthread_mutex_init(&pg.lock, NULL);
    CHECK(pthread_create(&t, NULL, ping, &pg) == 0);
    clock_gettime(CLOCK_MONOTONIC, &t0);
    st = gmmdet_subscriber_wait(s, 30 * SECOND, &v);
    clock_gettime(CLOCK_MONOTONIC, &t1);
    pthread_mutex_lock(&pg.lock);
    pg.done = 1;
    pthread_mutex_unlock(&pg.lock);
    pthread_join(t, NULL);
    pthread_mutex_destroy(&pg.lock);
    EXPECT(st, GMMDET_INTERRUPTED, "");
    CHECK(t1.tv_sec - t0.tv_sec < 20);
}

/* Opening, waiting on and closing ports leaves every disposition as the host set it. */
static void check_signals(const char *service) {
    struct sigaction saved[WATCHED];
    gmmdet_publisher *p = NULL;
    gmmdet_subscriber *s = NULL;
    gmmdet_verdict_view v;
    install_host_handlers(saved);
    EXPECT_OK(gmmdet_publisher_open(service, 4, DIM, GMMDET_HEAD_SOFTMAX, NULL, &p));
    EXPECT_OK(gmmdet_subscriber_open(service, NULL, &s));
    expect_dispositions(__LINE__, "by opening a publisher and a subscriber", saved);
    EXPECT(gmmdet_publisher_wait_for_scorer(p, 5000000ull), GMMDET_TIMEOUT, "");
    EXPECT(gmmdet_subscriber_wait(s, 5000000ull, &v), GMMDET_TIMEOUT, "");
    expect_dispositions(__LINE__, "by waiting", saved);
    check_interrupted_wait(s);
    expect_dispositions(__LINE__, "by an interrupted wait", saved);
    EXPECT_OK(gmmdet_publisher_close(&p));
    EXPECT_OK(gmmdet_subscriber_close(&s));
    expect_dispositions(__LINE__, "by closing", saved);
}

/* ---- Scorer --------------------------------------------------------------------------- */

/* Writes `len` bytes of `data` to a new file under /tmp; returns its path in `path`. */
static int scratch_file(char *path, size_t cap, const void *data, size_t len) {
    int fd;
    snprintf(path, cap, "/tmp/gmmdet-contract-XXXXXX");
    fd = mkstemp(path);
    if (fd < 0)
        return -1;
    if (len > 0 && write(fd, data, len) != (ssize_t)len) {
        close(fd);
        return -1;
    }
    return close(fd);
}

static unsigned char *read_whole(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    unsigned char *buf;
    long size;
    if (!f)
        return NULL;
    fseek(f, 0, SEEK_END);
    size = ftell(f);
    fseek(f, 0, SEEK_SET);
    buf = malloc(size > 0 ? (size_t)size : 1);
    if (buf && fread(buf, 1, (size_t)size, f) != (size_t)size) {
        free(buf);
        buf = NULL;
    }
    fclose(f);
    *len = (size_t)size;
    return buf;
}

/* One broken model file: opening it is GMMDET_ERR_MODEL with a message naming the file. */
static void expect_bad_model(int line, const char *what, const unsigned char *bytes, size_t len) {
    char path[64];
    gmmdet_scorer *s = NULL;
    if (scratch_file(path, sizeof path, bytes, len) != 0) {
        fail(line, what, "cannot write a scratch file");
        return;
    }
    expect_status(line, what, gmmdet_scorer_open(path, &s), GMMDET_ERR_MODEL, path);
    expect_true(line, "no scorer from a bad model", s == NULL);
    unlink(path);
}

static void check_bad_models(const char *model) {
    size_t len = 0;
    unsigned char *bytes = read_whole(model, &len);
    gmmdet_scorer *s = NULL;
    static const char text[] = "not a model\n";
    EXPECT(gmmdet_scorer_open("/nonexistent/gmmdet/model.safetensors", &s), GMMDET_ERR_MODEL,
           "/nonexistent/gmmdet/model.safetensors");
    EXPECT(gmmdet_scorer_open("/tmp", &s), GMMDET_ERR_MODEL, "/tmp");
    CHECK(s == NULL);
    expect_bad_model(__LINE__, "an empty file", (const unsigned char *)"", 0);
    expect_bad_model(__LINE__, "a text file", (const unsigned char *)text, sizeof text - 1);
    CHECK(bytes != NULL && len > 64);
    if (!bytes)
        return;
    expect_bad_model(__LINE__, "a truncated model", bytes, len / 2);
    /* One byte of the tensors flipped: the checksum catches it. */
    bytes[len - len / 4] ^= 0x40;
    expect_bad_model(__LINE__, "a model with a flipped byte", bytes, len);
    bytes[len - len / 4] ^= 0x40;
    /* One byte of the metadata's JSON changed. */
    bytes[8 + 2] ^= 0x01;
    expect_bad_model(__LINE__, "a model with corrupt metadata", bytes, len);
    free(bytes);
}

static void check_scorer_open_and_info(const char *model, gmmdet_scorer **out) {
    gmmdet_model_info info;
    EXPECT(gmmdet_scorer_open(NULL, out), GMMDET_ERR_NULL, "model_path");
    EXPECT(gmmdet_scorer_open(model, NULL), GMMDET_ERR_NULL, "out");
    EXPECT_OK(gmmdet_scorer_open(model, out));
    EXPECT(gmmdet_scorer_info(NULL, &info), GMMDET_ERR_NULL, "scorer");
    EXPECT(gmmdet_scorer_info(*out, NULL), GMMDET_ERR_NULL, "out");
    EXPECT_OK(gmmdet_scorer_info(*out, &info));
    CHECK(info.logit_dim == DIM && info.head == GMMDET_HEAD_SOFTMAX && info.num_classes == DIM - 1);
    CHECK(info.reserved == 0 && info.model_id != 0);
    CHECK(info.has_threshold == 1 && info.threshold == info.threshold);
}

/* Buffers of the largest frame and one row more, shared by the scorer checks. */
struct big_frame {
    float *logits;               /* (BIG + 1) x DIM */
    gmmdet_verdict *records[2];  /* BIG + 1 each */
};

#define BIG GMMDET_MAX_DETECTIONS

static int big_frame_new(struct big_frame *b) {
    size_t i, rows = (size_t)BIG + 1;
    b->logits = calloc(rows * DIM, sizeof(float));
    b->records[0] = calloc(rows, sizeof(gmmdet_verdict));
    b->records[1] = calloc(rows, sizeof(gmmdet_verdict));
    if (!b->logits || !b->records[0] || !b->records[1])
        return -1;
    for (i = 0; i < rows * DIM; i++)
        b->logits[i] = (float)((i * 7919) % 23) - 11.0f;
    return 0;
}

static void big_frame_free(struct big_frame *b) {
    free(b->logits);
    free(b->records[0]);
    free(b->records[1]);
}

/* Shapes and NULLs of gmmdet_scorer_score, on 2 rows. */
static void check_score_arguments(gmmdet_scorer *s, const struct big_frame *big) {
    float logits[2 * DIM];
    uint32_t labels[2] = {0, 1};
    gmmdet_verdict rec[4]; /* 64 bytes: room for 2 x DIM floats in the overlap cases */
    float pc[3 * (DIM - 1)];
    const size_t c = DIM - 1;
    memset(logits, 0, sizeof logits);
    EXPECT(gmmdet_scorer_score(NULL, logits, 2, DIM, NULL, rec, 2, NULL, 0), GMMDET_ERR_NULL,
           "scorer");
    EXPECT(gmmdet_scorer_score(s, NULL, 2, DIM, NULL, rec, 2, NULL, 0), GMMDET_ERR_NULL, "logits");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM, NULL, NULL, 2, NULL, 0), GMMDET_ERR_NULL,
           "records");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM - 1, NULL, rec, 2, NULL, 0), GMMDET_ERR_ARGUMENT,
           "logit_dim");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM + 1, NULL, rec, 2, NULL, 0), GMMDET_ERR_ARGUMENT,
           "logit_dim");
    EXPECT(gmmdet_scorer_score(s, logits, 2, 0, NULL, rec, 2, NULL, 0), GMMDET_ERR_ARGUMENT,
           "logit_dim");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM, NULL, rec, 1, NULL, 0), GMMDET_ERR_SIZE,
           "records_len");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM, NULL, rec, 3, NULL, 0), GMMDET_ERR_SIZE,
           "records_len");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM, NULL, rec, 2, pc, 2 * c - 1), GMMDET_ERR_SIZE,
           "per_class_len");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM, NULL, rec, 2, pc, 3 * c), GMMDET_ERR_SIZE,
           "per_class_len");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM, NULL, rec, 2, pc, 0), GMMDET_ERR_SIZE,
           "per_class_len");
    EXPECT(gmmdet_scorer_score(s, big->logits, BIG + 1, DIM, NULL, big->records[0], BIG + 1, NULL,
                               0),
           GMMDET_ERR_ARGUMENT, "num_detections");
    /* Misaligned and overlapping buffers are refused, not read or written. */
    EXPECT(gmmdet_scorer_score(s, (const float *)(const void *)((const char *)logits + 1), 2, DIM,
                               NULL, rec, 2, NULL, 0),
           GMMDET_ERR_ARGUMENT, "logits");
    EXPECT(gmmdet_scorer_score(s, logits, 2, DIM, NULL, rec, 2, (float *)(void *)rec, 2 * c),
           GMMDET_ERR_ARGUMENT, "overlap");
    EXPECT(gmmdet_scorer_score(s, (const float *)(const void *)rec, 2, DIM, NULL, rec, 2, NULL, 0),
           GMMDET_ERR_ARGUMENT, "overlap");
    EXPECT_OK(gmmdet_scorer_score(s, logits, 2, DIM, labels, rec, 2, pc, 2 * c));
    CHECK(rec[0].predicted_class == 0 && rec[1].predicted_class == 1);
    EXPECT_OK(gmmdet_scorer_score(s, logits, 2, DIM, NULL, rec, 2, NULL, 0));
    CHECK(rec[0].predicted_class == UINT32_MAX && (rec[0].flags & GMMDET_CLASS_DISAGREES) == 0);
    EXPECT_OK(gmmdet_scorer_score(s, logits, 0, DIM, NULL, rec, 0, pc, 0));
}

struct shared_scorer {
    gmmdet_scorer *scorer;
    const struct big_frame *big;
    pthread_barrier_t start;
    pthread_mutex_t lock;
    int stop;
    int ok[2], busy[2], other[2];
    char busy_message[2][256];
};

static int stopped(struct shared_scorer *sh, int set) {
    int stop;
    pthread_mutex_lock(&sh->lock);
    sh->stop |= set;
    stop = sh->stop;
    pthread_mutex_unlock(&sh->lock);
    return stop;
}

static double seconds_now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

/* Scores the largest frame until either thread finds the scorer busy, for at most 20 s: on two
 * cores the calls overlap within a few; bounded by time, not by a count, so a loaded machine
 * only takes longer. */
static void *score_concurrently(struct shared_scorer *sh, int me) {
    double end;
    pthread_barrier_wait(&sh->start);
    end = seconds_now() + 20.0;
    while (!stopped(sh, 0) && seconds_now() < end) {
        gmmdet_status st = gmmdet_scorer_score(sh->scorer, sh->big->logits, BIG, DIM, NULL,
                                               sh->big->records[me], BIG, NULL, 0);
        if (st == GMMDET_OK) {
            sh->ok[me]++;
        } else if (st == GMMDET_ERR_THREAD) {
            sh->busy[me]++;
            snprintf(sh->busy_message[me], sizeof sh->busy_message[me], "%s", gmmdet_last_error());
            stopped(sh, 1);
        } else {
            sh->other[me]++;
        }
    }
    return NULL;
}

static void *score_first(void *arg) {
    return score_concurrently(arg, 0);
}
static void *score_second(void *arg) {
    return score_concurrently(arg, 1);
}

/* Two threads scoring with one scorer at once: one gets GMMDET_ERR_THREAD, never a race.
 * Frames of the largest size make the calls overlap. */
static void check_scorer_threads(gmmdet_scorer *s, const struct big_frame *big) {
    struct shared_scorer sh;
    pthread_t a, b;
    int i;
    memset(&sh, 0, sizeof sh);
    sh.scorer = s;
    sh.big = big;
    pthread_barrier_init(&sh.start, NULL, 2);
    pthread_mutex_init(&sh.lock, NULL);
    CHECK(pthread_create(&a, NULL, score_first, &sh) == 0);
    CHECK(pthread_create(&b, NULL, score_second, &sh) == 0);
    pthread_join(a, NULL);
    pthread_join(b, NULL);
    pthread_barrier_destroy(&sh.start);
    pthread_mutex_destroy(&sh.lock);
    CHECK(sh.other[0] == 0 && sh.other[1] == 0);
    CHECK(sh.ok[0] + sh.ok[1] > 0);
    /* valgrind runs one thread at a time, so there the calls need not overlap: it checks the
     * memory of two threads sharing a scorer, the plain run checks that one is refused. */
    if (getenv("CONTRACT_THREADS_SERIALISED") == NULL)
        CHECK(sh.busy[0] + sh.busy[1] > 0);
    for (i = 0; i < 2; i++)
        if (sh.busy[i])
            expect_true(__LINE__, "a busy scorer's message names the thread rule",
                        contains_word(sh.busy_message[i], "thread"));
}

static void *close_elsewhere(void *arg) {
    EXPECT_OK(gmmdet_scorer_close((gmmdet_scorer **)arg));
    return NULL;
}

static void check_scorer(const char *model) {
    gmmdet_scorer *s = NULL;
    gmmdet_model_info info;
    struct big_frame big;
    pthread_t t;
    check_bad_models(model);
    check_scorer_open_and_info(model, &s);
    if (!s || big_frame_new(&big) != 0)
        abort();
    check_score_arguments(s, &big);
    check_scorer_threads(s, &big);
    big_frame_free(&big);
    /* Closed on another thread than the one that opened it: scorers may move. */
    CHECK(pthread_create(&t, NULL, close_elsewhere, &s) == 0);
    pthread_join(t, NULL);
    CHECK(s == NULL);
    EXPECT(gmmdet_scorer_info(s, &info), GMMDET_ERR_NULL, "scorer");
    EXPECT(gmmdet_scorer_score(s, NULL, 0, DIM, NULL, NULL, 0, NULL, 0), GMMDET_ERR_NULL,
           "scorer");
    EXPECT_OK(gmmdet_scorer_close(&s));
    EXPECT(gmmdet_scorer_close(NULL), GMMDET_ERR_NULL, "scorer");
}

/* ---- The checks mode ------------------------------------------------------------------ */

static void check_ports_on_idle_service(const char *idle) {
    gmmdet_publisher *p = NULL, *other = NULL;
    check_publisher_open(idle);
    check_qos_ranges(idle);
    check_service_names();
    EXPECT_OK(gmmdet_publisher_open(idle, 5, DIM, GMMDET_HEAD_SOFTMAX, NULL, &p));
    EXPECT_OK(gmmdet_publisher_open(idle, 6, DIM, GMMDET_HEAD_SOFTMAX, NULL, &other));
    if (p && other) {
        check_publisher_arguments(p);
        check_loan_tokens(p, other);
    }
    EXPECT_OK(gmmdet_publisher_close(&p));
    EXPECT_OK(gmmdet_publisher_close(&other));
    CHECK(p == NULL && other == NULL);
    check_subscriber_arguments(idle);
    check_closed_handles(idle);
    check_port_threads(idle);
}

static void check_ports_with_scorer(const char *service) {
    gmmdet_publisher *p = NULL;
    gmmdet_subscriber *s = NULL, *other = NULL;
    uint32_t n = 0;
    EXPECT_OK(gmmdet_subscriber_open(service, NULL, &s));
    EXPECT_OK(gmmdet_subscriber_open(service, NULL, &other));
    EXPECT_OK(gmmdet_publisher_open(service, 7, DIM, GMMDET_HEAD_SOFTMAX, NULL, &p));
    if (!p || !s || !other)
        return;
    EXPECT_OK(gmmdet_publisher_wait_for_scorer(p, 10 * SECOND));
    EXPECT_OK(gmmdet_publisher_scorers(p, &n));
    CHECK(n == 1);
    EXPECT_OK(gmmdet_subscriber_scorers(s, &n));
    CHECK(n == 1);
    check_view_tokens(p, s, other);
    check_qos_mismatch(service);
    EXPECT_OK(gmmdet_publisher_close(&p));
    EXPECT_OK(gmmdet_subscriber_close(&s));
    EXPECT_OK(gmmdet_subscriber_close(&other));
}

/* What the scorer serves, asked over the control service, is what the model file says. */
static void check_served_model(const char *model, const char *service, const char *idle) {
    gmmdet_scorer *s = NULL;
    gmmdet_model_info served, file;
    memset(&served, 0xab, sizeof served);
    EXPECT(gmmdet_served_model(NULL, NULL, SECOND, &served), GMMDET_ERR_NULL, "service");
    EXPECT(gmmdet_served_model(service, NULL, SECOND, NULL), GMMDET_ERR_NULL, "out");
    EXPECT(gmmdet_served_model("", NULL, SECOND, &served), GMMDET_ERR_ARGUMENT, "service");
    /* No scorer on the idle service: a timeout, *out untouched. */
    EXPECT(gmmdet_served_model(idle, NULL, SECOND / 5, &served), GMMDET_TIMEOUT, "");
    CHECK(served.logit_dim == 0xabababab);
    EXPECT_OK(gmmdet_served_model(service, NULL, 10 * SECOND, &served));
    EXPECT_OK(gmmdet_scorer_open(model, &s));
    EXPECT_OK(gmmdet_scorer_info(s, &file));
    CHECK(served.logit_dim == file.logit_dim && served.head == file.head);
    CHECK(served.num_classes == file.num_classes && served.model_id == file.model_id);
    CHECK(served.has_threshold == file.has_threshold && served.threshold == file.threshold);
    CHECK(served.reserved == 0);
    EXPECT_OK(gmmdet_scorer_close(&s));
}

static int run_checks(const char *model, const char *service, const char *version) {
    char idle[256];
    snprintf(idle, sizeof idle, "%s-idle", service);
    check_versions(version);
    check_status_names();
    check_signals(idle);
    check_ports_on_idle_service(idle);
    check_ports_with_scorer(service);
    check_served_model(model, service, idle);
    check_event_loop(service);
    check_wrong_kinds(idle, model);
    check_scorer(model);
    printf("contract: %d checks, %d failed\n", checks, failures);
    return failures == 0 ? 0 : 1;
}

/* ---- The score mode ------------------------------------------------------------------- */

struct score_job {
    const char *model, *logits, *labels, *out;
    uint32_t n;
    int per_class;
};

static int die(const char *what, gmmdet_status st) {
    fprintf(stderr, "contract score: %s: %s: %s\n", what, gmmdet_status_name(st),
            gmmdet_last_error());
    return 1;
}

/* Reads exactly `len` bytes of `path` into a new buffer (at least one byte). */
static void *read_exact(const char *path, size_t len) {
    size_t got = 0;
    unsigned char *buf = read_whole(path, &got);
    if (buf && got != len) {
        fprintf(stderr, "contract score: %s holds %zu bytes, expected %zu\n", path, got, len);
        free(buf);
        return NULL;
    }
    if (!buf)
        fprintf(stderr, "contract score: cannot read %s\n", path);
    return buf;
}

static uint32_t bits(float x) {
    uint32_t b;
    memcpy(&b, &x, sizeof b);
    return b;
}

static int write_records(const char *out, const gmmdet_verdict *rec, const float *pc, uint32_t n,
                         uint32_t c) {
    FILE *f = fopen(out, "w");
    uint32_t i, j;
    if (!f)
        return 1;
    for (i = 0; i < n; i++) {
        fprintf(f, "%08" PRIx32 " %" PRIu32 " %" PRIu32 " %" PRIu32, bits(rec[i].max_log_likelihood),
                rec[i].best_class, rec[i].predicted_class, rec[i].flags);
        for (j = 0; pc && j < c; j++)
            fprintf(f, " %08" PRIx32, bits(pc[(size_t)i * c + j]));
        fputc('\n', f);
    }
    return fclose(f) != 0;
}

static int score_file(const struct score_job *job) {
    gmmdet_scorer *s = NULL;
    gmmdet_model_info info;
    gmmdet_status st = gmmdet_scorer_open(job->model, &s);
    float *logits = NULL, *pc = NULL;
    uint32_t *labels = NULL;
    gmmdet_verdict *rec = NULL;
    size_t rows = job->n;
    int rc = 1;
    if (st != GMMDET_OK)
        return die(job->model, st);
    gmmdet_scorer_info(s, &info);
    logits = read_exact(job->logits, rows * info.logit_dim * sizeof(float));
    labels = job->labels ? read_exact(job->labels, rows * sizeof(uint32_t)) : NULL;
    rec = malloc((rows ? rows : 1) * sizeof *rec);
    pc = job->per_class ? malloc((rows * info.num_classes + 1) * sizeof(float)) : NULL;
    if (logits && (labels || !job->labels) && rec && (pc || !job->per_class)) {
        st = gmmdet_scorer_score(s, logits, job->n, info.logit_dim, labels, rec, rows, pc,
                                 pc ? rows * info.num_classes : 0);
        rc = st != GMMDET_OK ? die("gmmdet_scorer_score", st)
                             : write_records(job->out, rec, pc, job->n, info.num_classes);
    }
    free(logits);
    free(labels);
    free(rec);
    free(pc);
    gmmdet_scorer_close(&s);
    return rc;
}

static int run_score(int argc, char **argv) {
    struct score_job job;
    int i;
    memset(&job, 0, sizeof job);
    if (argc < 6)
        return 2;
    job.model = argv[2];
    job.logits = argv[3];
    job.n = (uint32_t)strtoul(argv[4], NULL, 10);
    for (i = 5; i < argc - 1; i++) {
        if (strcmp(argv[i], "--labels") == 0 && i + 1 < argc - 1)
            job.labels = argv[++i];
        else if (strcmp(argv[i], "--per-class") == 0)
            job.per_class = 1;
        else
            return 2;
    }
    job.out = argv[argc - 1];
    return score_file(&job);
}

int main(int argc, char **argv) {
    int rc = 2;
    if (argc == 5 && strcmp(argv[1], "checks") == 0)
        rc = run_checks(argv[2], argv[3], argv[4]);
    else if (argc >= 6 && strcmp(argv[1], "score") == 0)
        rc = run_score(argc, argv);
    if (rc == 2)
        fprintf(stderr, "usage: contract checks MODEL SERVICE VERSION\n"
                        "       contract score MODEL LOGITS N [--labels LABELS] [--per-class] OUT\n");
    return rc;
}
