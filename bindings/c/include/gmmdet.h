/* gmmdet.h: the C ABI of libgmmdet_c (built from bindings/c/ in this repository).
 *
 * Three kinds of handle, each opaque and owned by the caller from open to close:
 *   gmmdet_publisher   publishes logit batches to NAME/logits, zero-copy (loan, write, send);
 *   gmmdet_subscriber  receives verdict batches from NAME/verdicts as views into shared memory;
 *   gmmdet_scorer      scores logits in this process, with the kernel and policy of `gmmdet serve`.
 * The message layouts are in gmmdet_ipc.h and ../../../docs/schema.md.
 *
 * Errors. Every function that can fail returns a gmmdet_status: GMMDET_OK (0), a positive
 * outcome that is not an error (GMMDET_TIMEOUT, GMMDET_INTERRUPTED), or a negative error code.
 * After an error, gmmdet_last_error() gives a message naming what was wrong, for this thread.
 * A NULL pointer, a wrong size, a value out of range, a closed handle or a handle used from the
 * wrong thread is an error code, never a crash; a Rust panic never crosses this boundary (it
 * becomes GMMDET_ERR_PANIC).
 *
 * Threads. iceoryx2 ports may not move between threads: a publisher or subscriber is bound to
 * the thread that opened it, and every call from another thread returns GMMDET_ERR_THREAD. A
 * scorer may move between threads but not be used by two at once (GMMDET_ERR_THREAD); give
 * each thread its own. gmmdet_last_error() is per thread. A close must not run at the same
 * time as any other call on the same handle (from any thread): the thread checks read the
 * handle, which the close frees.
 *
 * Signals. The library installs no signal handler: SIGINT, SIGTERM and the rest stay the host's.
 * A gmmdet_subscriber_wait cut short by a signal returns GMMDET_INTERRUPTED, so the host can look
 * at its own flags (gmmdet_publisher_wait_for_scorer sleeps on through signals).
 *
 * Closing. gmmdet_*_close(&handle) frees the handle and sets it to NULL, so a closed handle
 * passed again is GMMDET_ERR_NULL; closing NULL is GMMDET_OK. Do not keep copies of a handle
 * past its close. Closing a publisher discards its unsent loans; closing a subscriber releases
 * its views; neither may be used afterwards.
 *
 * Versions. gmmdet_abi_version() is (major << 16) | minor of the library. A program built
 * against this header runs with a library of the same major and a minor at least this
 * header's (GMMDET_ABI_COMPATIBLE). The major changes with any incompatible change: a function
 * removed or changed, a struct's layout, a status code's meaning. The minor changes when
 * something is added. The message schema has its own version (GMMDET_SCHEMA_VERSION), which
 * gmmdet_schema_version() reports for the library. */
#ifndef GMMDET_H
#define GMMDET_H

#include <stddef.h>
#include <stdint.h>

#include "gmmdet_ipc.h"

#ifdef __cplusplus
extern "C" {
#endif

#define GMMDET_ABI_VERSION_MAJOR 1u
#define GMMDET_ABI_VERSION_MINOR 1u
#define GMMDET_ABI_VERSION ((GMMDET_ABI_VERSION_MAJOR << 16) | GMMDET_ABI_VERSION_MINOR)
/* True when a library reporting `lib` serves a program built against this header. (The minor
 * is compared as `minor + 1 > MINOR`, not `minor >= MINOR`: with MINOR 0 the latter is always
 * true and fails -Wextra -Werror's -Wtype-limits.) */
#define GMMDET_ABI_COMPATIBLE(lib) \
    (((lib) >> 16) == GMMDET_ABI_VERSION_MAJOR && ((lib) & 0xffffu) + 1u > GMMDET_ABI_VERSION_MINOR)

/* Largest logit dimension a publisher or scorer takes: the scorer kernel's limit (it also
 * bounds the shared memory of the largest frame). */
#define GMMDET_MAX_LOGIT_DIM 4096u

typedef int32_t gmmdet_status;

#define GMMDET_OK 0
/* gmmdet_subscriber_wait, gmmdet_publisher_wait_for_scorer: nothing within the timeout. */
#define GMMDET_TIMEOUT 1
/* gmmdet_subscriber_wait: a signal arrived before a batch did. */
#define GMMDET_INTERRUPTED 2
/* A required pointer is NULL (a closed handle is NULL). */
#define GMMDET_ERR_NULL (-1)
/* A value is out of range: a head, a logit dimension (or one that is not the model's), a
 * detection count, a service name, a QoS value; or a misaligned or overlapping buffer. */
#define GMMDET_ERR_ARGUMENT (-2)
/* A buffer's length does not match what the call needs. */
#define GMMDET_ERR_SIZE (-3)
/* Not a live handle of this kind (closed, another kind, misaligned), or a loan or view that is
 * not (or no longer) this handle's. */
#define GMMDET_ERR_HANDLE (-4)
/* A publisher or subscriber used from another thread than its own; a scorer used by two. */
#define GMMDET_ERR_THREAD (-5)
/* More loans (publisher) or views (subscriber) outstanding than the service allows (2 each). */
#define GMMDET_ERR_LIMIT (-6)
/* iceoryx2 failed (the message says where), or QoS that does not match the service. */
#define GMMDET_ERR_TRANSPORT (-7)
/* The model file cannot be read, is not a gmmdet model, or fails its checksum. */
#define GMMDET_ERR_MODEL (-8)
/* A bug in gmmdet, caught at the boundary; the handle should be closed. */
#define GMMDET_ERR_PANIC (-9)
/* The library's ABI does not serve this header (ABI 1.1): what the C++ wrapper raises when
 * GMMDET_ABI_COMPATIBLE(gmmdet_abi_version()) is false; a C program checks that macro itself. */
#define GMMDET_ERR_VERSION (-10)

/* "GMMDET_OK", "GMMDET_ERR_NULL", ...; "unknown status" for other values. Static storage. */
const char *gmmdet_status_name(gmmdet_status status);
/* The message of this thread's last error; "" when the last call on this thread succeeded.
 * Valid until the next gmmdet call on this thread. Never NULL. */
const char *gmmdet_last_error(void);

/* (major << 16) | minor of the library. */
uint32_t gmmdet_abi_version(void);
/* The message schema version the library speaks (GMMDET_SCHEMA_VERSION of its build). */
uint32_t gmmdet_schema_version(void);
/* The library's package version, e.g. "0.1.0". Static storage. */
const char *gmmdet_version_string(void);

/* Quality of service. Every process on a service must state the same values (docs/schema.md);
 * gmmdet_qos_default gives gmmdet's defaults, which `gmmdet serve` uses unless told otherwise. */
typedef struct gmmdet_qos {
    uint32_t max_detectors;           /* 1..=48 */
    uint32_t max_verdict_subscribers; /* 1..=48 */
    uint32_t buffer;                  /* samples per subscriber queue, 1..=256 */
    uint32_t max_nodes;               /* nodes per service */
} gmmdet_qos;

gmmdet_status gmmdet_qos_default(gmmdet_qos *out);

/* ---- Publisher ------------------------------------------------------------------------ */

typedef struct gmmdet_publisher gmmdet_publisher;

/* A loaned logit sample of `num_detections` rows: write every meta and every logit, then send
 * it (or discard it). `metas` and `logits` point into shared memory; they are NULL when
 * num_detections is 0. `token` identifies the loan to its publisher; do not change it. */
typedef struct gmmdet_loan {
    gmmdet_detection_meta *metas; /* num_detections records */
    float *logits;                /* num_detections x logit_dim, row-major */
    uint32_t num_detections;
    uint32_t logit_dim;
    uint64_t token;
} gmmdet_loan;

/* Opens (or creates) NAME/logits for detector `detector_id`, whose logits have `logit_dim`
 * values per detection (1..=GMMDET_MAX_LOGIT_DIM) from `head` (GMMDET_HEAD_SOFTMAX or
 * GMMDET_HEAD_SIGMOID). `qos` may be NULL for the defaults. */
gmmdet_status gmmdet_publisher_open(const char *service, uint64_t detector_id, uint32_t logit_dim,
                                    uint32_t head, const gmmdet_qos *qos,
                                    gmmdet_publisher **out);

/* Loans a sample for `num_detections` rows (at most GMMDET_MAX_DETECTIONS). At most two loans
 * are outstanding per publisher (GMMDET_ERR_LIMIT). */
gmmdet_status gmmdet_publisher_loan(gmmdet_publisher *publisher, uint32_t num_detections,
                                    gmmdet_loan *out);

/* Sends a loan with its header (schema version, head, ids, publish time) and notifies the
 * scorer. `subscribers`, if not NULL, receives how many subscribers the batch reached. A loan of
 * this publisher is consumed whatever the outcome, and *loan is zeroed. A token that names none
 * of this publisher's loans (stale, copied, or another publisher's, still live there) is
 * GMMDET_ERR_HANDLE and leaves *loan as it was; so does a NULL or wrong-thread publisher. */
gmmdet_status gmmdet_publisher_send(gmmdet_publisher *publisher, gmmdet_loan *loan,
                                    uint64_t frame_id, uint64_t capture_ns,
                                    uint32_t *subscribers);

/* Returns an unsent loan; *loan is zeroed (tokens as in gmmdet_publisher_send). */
gmmdet_status gmmdet_publisher_discard(gmmdet_publisher *publisher, gmmdet_loan *loan);

/* Copies a frame from caller buffers (one copy, into shared memory), then sends it: `metas`
 * holds num_detections records and `logits` holds `logits_len` floats, which must be
 * num_detections x logit_dim. Either pointer may be NULL when num_detections is 0. It loans a
 * sample itself, so it is GMMDET_ERR_LIMIT while two loans are outstanding. */
gmmdet_status gmmdet_publisher_publish(gmmdet_publisher *publisher, uint64_t frame_id,
                                       uint64_t capture_ns, uint32_t num_detections,
                                       const gmmdet_detection_meta *metas, const float *logits,
                                       size_t logits_len, uint32_t *subscribers);

/* Scorers subscribed to NAME/logits now. A scorer subscribes last, once its model is loaded
 * and its verdict publisher is up: a count above 0 means frames sent now get verdicts. */
gmmdet_status gmmdet_publisher_scorers(const gmmdet_publisher *publisher, uint32_t *out);

/* Waits up to `timeout_ns` for a scorer to subscribe (polling, 1 ms apart): GMMDET_OK or
 * GMMDET_TIMEOUT. */
gmmdet_status gmmdet_publisher_wait_for_scorer(const gmmdet_publisher *publisher,
                                               uint64_t timeout_ns);

gmmdet_status gmmdet_publisher_close(gmmdet_publisher **publisher);

/* ---- Subscriber ----------------------------------------------------------------------- */

typedef struct gmmdet_subscriber gmmdet_subscriber;

/* A received verdict batch, read-only, in shared memory until released. The counts are the
 * header's, already checked against the payload. `per_class` is NULL when num_classes is 0,
 * `records` when num_detections is 0. */
typedef struct gmmdet_verdict_view {
    const gmmdet_verdict_batch_header *header;
    const gmmdet_verdict *records; /* num_detections records, in the detector's order */
    const float *per_class;        /* num_detections x num_classes, row-major */
    uint32_t num_detections;
    uint32_t num_classes;
    uint64_t token;
} gmmdet_verdict_view;

/* What a subscriber has counted missing (docs/schema.md, "Counting what was lost"). */
typedef struct gmmdet_loss_counters {
    uint64_t lost_frames;       /* frame ids skipped, per detector: every cause */
    uint64_t lost_batches;      /* scorer sequence numbers skipped: the verdict leg only */
    uint64_t scorer_restarts;   /* new scorer ids after the first */
    uint64_t detector_restarts; /* frame ids that went backwards */
    uint64_t rejected_batches;  /* batches whose header did not fit their payload or schema */
} gmmdet_loss_counters;

/* Opens (or creates) NAME/verdicts. `qos` may be NULL for the defaults. Only batches sent after
 * the open arrive (the service keeps no history). */
gmmdet_status gmmdet_subscriber_open(const char *service, const gmmdet_qos *qos,
                                     gmmdet_subscriber **out);

/* Waits up to `timeout_ns` (0: do not wait) for the next verdict batch: GMMDET_OK with *out
 * filled, GMMDET_TIMEOUT, or GMMDET_INTERRUPTED. At most two views are held at once
 * (GMMDET_ERR_LIMIT); release each promptly. */
gmmdet_status gmmdet_subscriber_wait(gmmdet_subscriber *subscriber, uint64_t timeout_ns,
                                     gmmdet_verdict_view *out);

/* Gives a view's sample back; *view is zeroed. A token that names none of this subscriber's
 * views (released, copied, or another subscriber's) is GMMDET_ERR_HANDLE and leaves *view as it
 * was. */
gmmdet_status gmmdet_subscriber_release(gmmdet_subscriber *subscriber, gmmdet_verdict_view *view);

gmmdet_status gmmdet_subscriber_counters(const gmmdet_subscriber *subscriber,
                                         gmmdet_loss_counters *out);

/* Scorers publishing to NAME/verdicts now. */
gmmdet_status gmmdet_subscriber_scorers(const gmmdet_subscriber *subscriber, uint32_t *out);

/* For an event loop (ABI 1.1): a file descriptor for poll/epoll/select (or a ROS executor's
 * wait set) that is readable while wake-ups are pending. When it is readable, call
 * gmmdet_subscriber_clear_wakeups, then gmmdet_subscriber_wait with a zero timeout until it
 * returns GMMDET_TIMEOUT: clearing first means a batch arriving meanwhile makes the descriptor
 * readable again, so none is left unseen (a level-triggered loop does not spin). Several
 * subscribers are waited on together by polling their descriptors. The descriptor belongs to
 * the subscriber: never close it, nor use it after gmmdet_subscriber_close. Any thread may poll
 * it; the calls on the subscriber stay on the thread that opened it (GMMDET_ERR_THREAD). */
gmmdet_status gmmdet_subscriber_fd(const gmmdet_subscriber *subscriber, int *out);

gmmdet_status gmmdet_subscriber_clear_wakeups(const gmmdet_subscriber *subscriber);

gmmdet_status gmmdet_subscriber_close(gmmdet_subscriber **subscriber);

/* ---- In-process scorer ---------------------------------------------------------------- */

typedef struct gmmdet_scorer gmmdet_scorer;

typedef struct gmmdet_model_info {
    uint32_t logit_dim;     /* D */
    uint32_t head;          /* GMMDET_HEAD_SOFTMAX or GMMDET_HEAD_SIGMOID */
    uint32_t num_classes;   /* C, the per-class vector's length */
    uint32_t has_threshold; /* 1 when the model carries theta_OSE */
    float threshold;        /* theta_OSE; -inf when has_threshold is 0 */
    uint32_t reserved;      /* 0 */
    uint64_t model_id;      /* FNV-1a 64 of the model file's bytes, as in verdict headers */
} gmmdet_model_info;

/* Loads, verifies and packs a model file written by `gmmdet fit` or the Python exporter. */
gmmdet_status gmmdet_scorer_open(const char *model_path, gmmdet_scorer **out);

gmmdet_status gmmdet_scorer_info(const gmmdet_scorer *scorer, gmmdet_model_info *out);

/* Scores `num_detections` rows of `logit_dim` logits (row-major, logit_dim must be the model's)
 * into caller-owned buffers, as `gmmdet serve` does, allocating nothing:
 *   records        num_detections records (records_len must be num_detections);
 *   per_class      NULL, or num_detections x num_classes floats (per_class_len must match);
 *   labels         NULL, or the detector's predicted class per row: echoed in predicted_class,
 *                  and CLASS_DISAGREES set where it differs from best_class. With NULL,
 *                  predicted_class is UINT32_MAX and CLASS_DISAGREES is never set.
 * A row with a NaN or infinite logit is INVALID_INPUT, not an error. */
gmmdet_status gmmdet_scorer_score(gmmdet_scorer *scorer, const float *logits,
                                  uint32_t num_detections, uint32_t logit_dim,
                                  const uint32_t *labels, gmmdet_verdict *records,
                                  size_t records_len, float *per_class, size_t per_class_len);

gmmdet_status gmmdet_scorer_close(gmmdet_scorer **scorer);

/* ---- Asking the scorer (ABI 1.1) ------------------------------------------------------ */

/* What the scorer of `service` serves (D, head, classes, threshold, model id), so a publisher
 * learns it without the model file: GMMDET_OK with *out filled, GMMDET_TIMEOUT when no scorer
 * answered within `timeout_ns` (*out untouched), GMMDET_ERR_TRANSPORT when one answered without
 * saying (an older scorer). `qos` may be NULL for the defaults. It makes an iceoryx2 node for the
 * question (milliseconds): ask once at start, not per frame. Any thread. */
gmmdet_status gmmdet_served_model(const char *service, const gmmdet_qos *qos,
                                  uint64_t timeout_ns, gmmdet_model_info *out);

#ifdef __cplusplus
}
#endif

#endif /* GMMDET_H */
