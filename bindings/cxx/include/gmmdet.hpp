// gmmdet.hpp: a header-only C++17 wrapper over the C ABI in gmmdet.h (libgmmdet_c).
//
// What it adds to gmmdet.h, and nothing else:
//   * RAII, move-only handles: Publisher, Subscriber, Scorer close themselves.
//   * Loan: a loaned logit sample that is discarded in its destructor unless sent
//     (Publisher::send consumes it). Batch: a received verdict batch that gives its
//     shared-memory sample back in its destructor.
//   * Span<T> and Rows<T>: non-owning views (C++17 has no std::span) over the metas, logits,
//     verdict records and per-class values, with the lengths the C calls checked.
//   * std::chrono timeouts and std::optional for "nothing arrived".
//
// Errors are exceptions. Every C call that returns a negative status throws gmmdet::Error,
// which carries the status (Error::status(), e.g. GMMDET_ERR_ARGUMENT), its name and the
// message of gmmdet_last_error() for that call. Sizes the wrapper checks itself (a logit span
// that is not rows x D, say) throw Error with GMMDET_ERR_SIZE before the C call. The positive
// statuses are results, not errors: GMMDET_TIMEOUT is an empty std::optional or a false;
// GMMDET_INTERRUPTED (a signal the host handles arrived during Subscriber::wait) throws
// gmmdet::Interrupted, which is deliberately not an Error, so a `catch (const gmmdet::Error&)`
// does not swallow it; catch it to look at your signal flags and wait again.
// Destructors never throw: a failed discard, release or close there is ignored. A close
// refused with GMMDET_ERR_THREAD (a Publisher or Subscriber destroyed on another thread than
// its own, a Scorer destroyed while another thread scores) leaves the handle open: it leaks.
// Destroy each on its own thread.
//
// Lifetimes and threads (as gmmdet.h states them): a Publisher or Subscriber belongs to the
// thread that opened it, and so do its Loans and Batches; a Loan or Batch must not outlive
// the handle it came from (like an iterator and its container): closing, destroying or
// move-assigning over a Publisher or Subscriber while one of its Loans or Batches is alive is
// undefined behaviour, since that Loan's or Batch's destructor then reaches a freed handle.
// A Scorer may move between threads but must not be used by two at once. The views a Loan or
// Batch hands out are valid while it is alive and not sent or released.
//
// Versions: every handle's constructor checks that the library loaded at run time serves
// this header (GMMDET_ABI_COMPATIBLE) and throws Error otherwise.
//
// Hot paths (loan, write, send, wait, release, score) allocate nothing of their own (iceoryx2
// 0.10 itself allocates once per loan, tests/alloc/capi_no_alloc.rs); constructors and thrown
// exceptions (an error, or Interrupted on a signal) allocate.
#ifndef GMMDET_HPP
#define GMMDET_HPP

#include "gmmdet.h"

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <ctime>
#include <optional>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>

namespace gmmdet {

// ---- Errors ---------------------------------------------------------------------------------

/// A gmmdet call failed: the status (< 0), its name, and what was wrong.
class Error : public std::runtime_error {
public:
    Error(gmmdet_status status, const std::string &what)
        : std::runtime_error(what), status_(status) {}

    gmmdet_status status() const noexcept { return status_; }
    const char *status_name() const noexcept { return gmmdet_status_name(status_); }

private:
    gmmdet_status status_;
};

/// Subscriber::wait was cut short by a signal the host handles (GMMDET_INTERRUPTED).
class Interrupted : public std::runtime_error {
public:
    Interrupted() : std::runtime_error("gmmdet: a signal interrupted the wait") {}
};

namespace detail {

/// Throws Error for a negative status, naming the call and the library's message; returns
/// the others (GMMDET_OK, GMMDET_TIMEOUT, GMMDET_INTERRUPTED).
inline gmmdet_status check(gmmdet_status status, const char *call) {
    if (status < 0) {
        // Read the message first: it is valid only until the next gmmdet call on this thread.
        std::string message = gmmdet_last_error();
        throw Error(status, std::string(call) + ": " + gmmdet_status_name(status) + ": " + message);
    }
    return status;
}

/// An Error raised by the wrapper itself, before any C call.
[[noreturn]] inline void fail(gmmdet_status status, const std::string &what) {
    throw Error(status, std::string("gmmdet: ") + gmmdet_status_name(status) + ": " + what);
}

/// Any std::chrono duration as the C calls' nanoseconds: negative or NaN is an argument error;
/// one beyond what int64 nanoseconds hold (hours::max(), say) saturates to UINT64_MAX, which
/// the library takes as "wait indefinitely", rather than overflowing in the conversion.
template <class Rep, class Period>
std::uint64_t to_ns(std::chrono::duration<Rep, Period> timeout, const char *call) {
    const double ns = std::chrono::duration<double, std::nano>(timeout).count();
    if (!(ns >= 0.0)) {
        fail(GMMDET_ERR_ARGUMENT, std::string(call) + ": the timeout is negative or NaN");
    }
    if (ns >= 9.0e18) {
        return UINT64_MAX;
    }
    return static_cast<std::uint64_t>(
        std::chrono::duration_cast<std::chrono::nanoseconds>(timeout).count());
}

/// A length that must fit the C call's uint32_t count.
inline std::uint32_t to_count(std::size_t n, const char *what) {
    if (n > GMMDET_MAX_DETECTIONS) {
        fail(GMMDET_ERR_ARGUMENT, std::string(what) + ": " + std::to_string(n) +
                                      " rows, more than GMMDET_MAX_DETECTIONS (" +
                                      std::to_string(GMMDET_MAX_DETECTIONS) + ")");
    }
    return static_cast<std::uint32_t>(n);
}

/// Refuses a library whose ABI does not serve this header.
inline void require_compatible_library() {
    const std::uint32_t lib = gmmdet_abi_version();
    if (!GMMDET_ABI_COMPATIBLE(lib)) {
        fail(GMMDET_ERR_VERSION,
             "libgmmdet_c has ABI " + std::to_string(lib >> 16) + "." +
                 std::to_string(lib & 0xffffu) + ", this header needs " +
                 std::to_string(GMMDET_ABI_VERSION_MAJOR) + ".x with x >= " +
                 std::to_string(GMMDET_ABI_VERSION_MINOR));
    }
}

} // namespace detail

// ---- Views ----------------------------------------------------------------------------------

/// A non-owning view of `size()` contiguous T (a minimal std::span). operator[] is unchecked,
/// at() throws std::out_of_range.
template <class T> class Span {
public:
    using element_type = T;
    using value_type = std::remove_cv_t<T>;
    using size_type = std::size_t;
    using iterator = T *;

    constexpr Span() noexcept = default;
    constexpr Span(T *data, std::size_t size) noexcept : data_(data), size_(size) {}
    template <std::size_t N> constexpr Span(T (&array)[N]) noexcept : data_(array), size_(N) {}
    /// From any contiguous container with data() and size() (std::vector, std::array, ...).
    template <class C,
              class = std::enable_if_t<
                  !std::is_same_v<std::decay_t<C>, Span> &&
                  std::is_convertible_v<decltype(std::declval<C &>().data()), T *>>>
    constexpr Span(C &container) noexcept : data_(container.data()), size_(container.size()) {}
    /// Span<T> -> Span<const T>.
    template <class U, class = std::enable_if_t<std::is_convertible_v<U (*)[], T (*)[]>>>
    constexpr Span(const Span<U> &other) noexcept : data_(other.data()), size_(other.size()) {}

    constexpr T *data() const noexcept { return data_; }
    constexpr std::size_t size() const noexcept { return size_; }
    constexpr bool empty() const noexcept { return size_ == 0; }
    constexpr T *begin() const noexcept { return data_; }
    constexpr T *end() const noexcept { return data_ + size_; }
    constexpr T &operator[](std::size_t i) const noexcept { return data_[i]; }
    T &at(std::size_t i) const {
        if (i >= size_) {
            throw std::out_of_range("gmmdet::Span::at: index " + std::to_string(i) +
                                    " of a span of " + std::to_string(size_));
        }
        return data_[i];
    }
    /// `count` elements from `offset`; throws std::out_of_range past the end.
    Span subspan(std::size_t offset, std::size_t count) const {
        if (offset > size_ || count > size_ - offset) {
            throw std::out_of_range("gmmdet::Span::subspan: [" + std::to_string(offset) + ", +" +
                                    std::to_string(count) + ") of a span of " +
                                    std::to_string(size_));
        }
        return Span(data_ + offset, count);
    }

private:
    T *data_ = nullptr;
    std::size_t size_ = 0;
};

/// A row-major matrix view: rows() x cols() T, row i at data() + i * cols().
template <class T> class Rows {
public:
    constexpr Rows() noexcept = default;
    constexpr Rows(T *data, std::size_t rows, std::size_t cols) noexcept
        : data_(data), rows_(rows), cols_(cols) {}

    constexpr T *data() const noexcept { return data_; }
    constexpr std::size_t rows() const noexcept { return rows_; }
    constexpr std::size_t cols() const noexcept { return cols_; }
    constexpr bool empty() const noexcept { return rows_ == 0 || cols_ == 0; }
    /// Every value, row after row.
    constexpr Span<T> flat() const noexcept { return Span<T>(data_, rows_ * cols_); }
    /// Row i, unchecked.
    constexpr Span<T> operator[](std::size_t i) const noexcept {
        return Span<T>(data_ + i * cols_, cols_);
    }
    /// Row i; throws std::out_of_range past the last row.
    Span<T> row(std::size_t i) const {
        if (i >= rows_) {
            throw std::out_of_range("gmmdet::Rows::row: row " + std::to_string(i) + " of " +
                                    std::to_string(rows_));
        }
        return (*this)[i];
    }

private:
    T *data_ = nullptr;
    std::size_t rows_ = 0;
    std::size_t cols_ = 0;
};

// ---- Plain data -----------------------------------------------------------------------------

using DetectionMeta = gmmdet_detection_meta;
using Verdict = gmmdet_verdict;
using VerdictBatchHeader = gmmdet_verdict_batch_header;
using LossCounters = gmmdet_loss_counters;
using ModelInfo = gmmdet_model_info;

enum class Head : std::uint32_t { softmax = GMMDET_HEAD_SOFTMAX, sigmoid = GMMDET_HEAD_SIGMOID };

/// Verdict.flags bits.
inline constexpr std::uint32_t accept_flag = GMMDET_ACCEPT;
inline constexpr std::uint32_t invalid_input_flag = GMMDET_INVALID_INPUT;
inline constexpr std::uint32_t dim_mismatch_flag = GMMDET_DIM_MISMATCH;
inline constexpr std::uint32_t class_disagrees_flag = GMMDET_CLASS_DISAGREES;

inline bool accepted(const Verdict &v) noexcept { return (v.flags & GMMDET_ACCEPT) != 0; }
/// Scored: neither INVALID_INPUT nor DIM_MISMATCH.
inline bool valid(const Verdict &v) noexcept {
    return (v.flags & (GMMDET_INVALID_INPUT | GMMDET_DIM_MISMATCH)) == 0;
}

/// Quality of service; every process on a service must state the same (docs/schema.md).
struct Qos {
    gmmdet_qos raw;

    /// gmmdet's defaults, which `gmmdet serve` uses unless told otherwise.
    static Qos defaults() {
        Qos q{};
        detail::check(gmmdet_qos_default(&q.raw), "gmmdet_qos_default");
        return q;
    }
};

/// CLOCK_MONOTONIC in nanoseconds, the clock of capture_ns and every time in the schema.
inline std::uint64_t monotonic_ns() noexcept {
    timespec t{};
    clock_gettime(CLOCK_MONOTONIC, &t);
    return static_cast<std::uint64_t>(t.tv_sec) * 1000000000u +
           static_cast<std::uint64_t>(t.tv_nsec);
}

/// The library's versions: ABI (major << 16 | minor), message schema, package.
inline std::uint32_t abi_version() noexcept { return gmmdet_abi_version(); }
inline std::uint32_t schema_version() noexcept { return gmmdet_schema_version(); }
inline const char *version_string() noexcept { return gmmdet_version_string(); }

// ---- Publisher ------------------------------------------------------------------------------

class Publisher;

/// A loaned logit sample in shared memory: write every meta and every logit row, then pass
/// it to Publisher::send. Destroyed unsent, it is discarded.
class Loan {
public:
    Loan() noexcept = default;
    Loan(const Loan &) = delete;
    Loan &operator=(const Loan &) = delete;
    Loan(Loan &&other) noexcept : publisher_(other.publisher_), loan_(other.loan_) {
        other.forget();
    }
    Loan &operator=(Loan &&other) noexcept {
        if (this != &other) {
            discard_quietly();
            publisher_ = other.publisher_;
            loan_ = other.loan_;
            other.forget();
        }
        return *this;
    }
    ~Loan() { discard_quietly(); }

    /// True while the loan holds a sample (not sent, discarded or moved from).
    explicit operator bool() const noexcept { return publisher_ != nullptr; }
    std::size_t size() const noexcept { return loan_.num_detections; }
    std::size_t logit_dim() const noexcept { return loan_.logit_dim; }
    /// size() records: boxes, score, predicted label.
    Span<DetectionMeta> metas() const noexcept { return Span<DetectionMeta>(loan_.metas, size()); }
    /// size() x logit_dim() logits, row-major: where a detector's output copy lands.
    Rows<float> logits() const noexcept { return Rows<float>(loan_.logits, size(), logit_dim()); }

    /// Gives the sample back unsent (also what the destructor does).
    void discard() {
        if (publisher_ != nullptr) {
            gmmdet_publisher *p = publisher_;
            publisher_ = nullptr;
            detail::check(gmmdet_publisher_discard(p, &loan_), "gmmdet_publisher_discard");
        }
    }

private:
    friend class Publisher;
    Loan(gmmdet_publisher *publisher, const gmmdet_loan &loan) noexcept
        : publisher_(publisher), loan_(loan) {}
    void forget() noexcept {
        publisher_ = nullptr;
        loan_ = gmmdet_loan{};
    }
    void discard_quietly() noexcept {
        if (publisher_ != nullptr) {
            (void)gmmdet_publisher_discard(publisher_, &loan_);
            forget();
        }
    }

    gmmdet_publisher *publisher_ = nullptr;
    gmmdet_loan loan_{};
};

/// Publishes logit batches to NAME/logits for one detector.
class Publisher {
public:
    Publisher(const std::string &service, std::uint64_t detector_id, std::uint32_t logit_dim,
              Head head, const std::optional<Qos> &qos = std::nullopt) {
        detail::require_compatible_library();
        detail::check(gmmdet_publisher_open(service.c_str(), detector_id, logit_dim,
                                            static_cast<std::uint32_t>(head),
                                            qos ? &qos->raw : nullptr, &handle_),
                      "gmmdet_publisher_open");
    }
    Publisher(const Publisher &) = delete;
    Publisher &operator=(const Publisher &) = delete;
    Publisher(Publisher &&other) noexcept : handle_(std::exchange(other.handle_, nullptr)) {}
    Publisher &operator=(Publisher &&other) noexcept {
        if (this != &other) {
            close_quietly();
            handle_ = std::exchange(other.handle_, nullptr);
        }
        return *this;
    }
    ~Publisher() { close_quietly(); }

    /// Loans a sample for `num_detections` rows (at most two loans outstanding).
    Loan loan(std::size_t num_detections) {
        gmmdet_loan raw{};
        detail::check(gmmdet_publisher_loan(handle_, detail::to_count(num_detections, "loan"),
                                            &raw),
                      "gmmdet_publisher_loan");
        return Loan(handle_, raw);
    }

    /// Sends a loan (consumed whatever the outcome) and notifies the scorer; returns how
    /// many subscribers the batch reached.
    std::uint32_t send(Loan &&loan, std::uint64_t frame_id, std::uint64_t capture_ns) {
        Loan taken(std::move(loan));
        if (!taken) {
            detail::fail(GMMDET_ERR_HANDLE, "send: the loan is empty (sent, discarded or moved)");
        }
        if (handle_ == nullptr) {
            detail::fail(GMMDET_ERR_NULL, "send: the publisher is closed or moved from");
        }
        if (taken.publisher_ != handle_) {
            // Not consumed: `taken` goes back to its own publisher as the exception unwinds.
            detail::fail(GMMDET_ERR_HANDLE, "send: the loan is another publisher's");
        }
        std::uint32_t subscribers = 0;
        gmmdet_loan raw = taken.loan_;
        taken.forget(); // the C call consumes it, error or not
        detail::check(gmmdet_publisher_send(handle_, &raw, frame_id, capture_ns, &subscribers),
                      "gmmdet_publisher_send");
        return subscribers;
    }

    /// Copies a frame (metas.size() rows; logits rows x D) into a sample and sends it.
    std::uint32_t publish(std::uint64_t frame_id, std::uint64_t capture_ns,
                          Span<const DetectionMeta> metas, Span<const float> logits) {
        std::uint32_t subscribers = 0;
        detail::check(gmmdet_publisher_publish(handle_, frame_id, capture_ns,
                                               detail::to_count(metas.size(), "publish"),
                                               metas.data(), logits.data(), logits.size(),
                                               &subscribers),
                      "gmmdet_publisher_publish");
        return subscribers;
    }

    /// Scorers subscribed now; above 0, frames sent now get verdicts.
    std::uint32_t scorers() const {
        std::uint32_t n = 0;
        detail::check(gmmdet_publisher_scorers(handle_, &n), "gmmdet_publisher_scorers");
        return n;
    }

    /// Waits up to `timeout` (any std::chrono duration) for a scorer to subscribe; false on
    /// timeout.
    template <class Rep, class Period>
    bool wait_for_scorer(std::chrono::duration<Rep, Period> timeout) const {
        return detail::check(gmmdet_publisher_wait_for_scorer(
                                 handle_, detail::to_ns(timeout, "wait_for_scorer")),
                             "gmmdet_publisher_wait_for_scorer") == GMMDET_OK;
    }

    /// Closes now (the destructor does it otherwise); discards unsent loans.
    void close() { detail::check(gmmdet_publisher_close(&handle_), "gmmdet_publisher_close"); }

    gmmdet_publisher *raw() const noexcept { return handle_; }

private:
    void close_quietly() noexcept { (void)gmmdet_publisher_close(&handle_); }

    gmmdet_publisher *handle_ = nullptr;
};

// ---- Subscriber -----------------------------------------------------------------------------

/// A received verdict batch, read-only in shared memory; released in its destructor.
class Batch {
public:
    Batch(const Batch &) = delete;
    Batch &operator=(const Batch &) = delete;
    Batch(Batch &&other) noexcept : subscriber_(other.subscriber_), view_(other.view_) {
        other.forget();
    }
    Batch &operator=(Batch &&other) noexcept {
        if (this != &other) {
            release_quietly();
            subscriber_ = other.subscriber_;
            view_ = other.view_;
            other.forget();
        }
        return *this;
    }
    ~Batch() { release_quietly(); }

    /// True while the batch holds its sample (not released or moved from).
    explicit operator bool() const noexcept { return subscriber_ != nullptr; }
    /// The header; only while the batch holds its sample (operator bool).
    const VerdictBatchHeader &header() const noexcept { return *view_.header; }
    std::size_t size() const noexcept { return view_.num_detections; }
    std::size_t num_classes() const noexcept { return view_.num_classes; }
    /// size() records, in the detector's order.
    Span<const Verdict> records() const noexcept {
        return Span<const Verdict>(view_.records, size());
    }
    /// size() x num_classes() per-class log-likelihoods; empty when the scorer sends none.
    Rows<const float> per_class() const noexcept {
        return Rows<const float>(view_.per_class, size(), num_classes());
    }

    /// Gives the sample back now (also what the destructor does).
    void release() {
        if (subscriber_ != nullptr) {
            gmmdet_subscriber *s = subscriber_;
            subscriber_ = nullptr;
            detail::check(gmmdet_subscriber_release(s, &view_), "gmmdet_subscriber_release");
        }
    }

private:
    friend class Subscriber;
    Batch(gmmdet_subscriber *subscriber, const gmmdet_verdict_view &view) noexcept
        : subscriber_(subscriber), view_(view) {}
    void forget() noexcept {
        subscriber_ = nullptr;
        view_ = gmmdet_verdict_view{};
    }
    void release_quietly() noexcept {
        if (subscriber_ != nullptr) {
            (void)gmmdet_subscriber_release(subscriber_, &view_);
            forget();
        }
    }

    gmmdet_subscriber *subscriber_ = nullptr;
    gmmdet_verdict_view view_{};
};

/// Receives verdict batches from NAME/verdicts.
class Subscriber {
public:
    explicit Subscriber(const std::string &service, const std::optional<Qos> &qos = std::nullopt) {
        detail::require_compatible_library();
        detail::check(gmmdet_subscriber_open(service.c_str(), qos ? &qos->raw : nullptr, &handle_),
                      "gmmdet_subscriber_open");
    }
    Subscriber(const Subscriber &) = delete;
    Subscriber &operator=(const Subscriber &) = delete;
    Subscriber(Subscriber &&other) noexcept : handle_(std::exchange(other.handle_, nullptr)) {}
    Subscriber &operator=(Subscriber &&other) noexcept {
        if (this != &other) {
            close_quietly();
            handle_ = std::exchange(other.handle_, nullptr);
        }
        return *this;
    }
    ~Subscriber() { close_quietly(); }

    /// The next verdict batch within `timeout` (any std::chrono duration; 0: do not wait);
    /// std::nullopt on timeout. Throws Interrupted when a signal the host handles cuts the wait
    /// short. At most two Batches may be alive at once (then Error GMMDET_ERR_LIMIT).
    template <class Rep, class Period>
    std::optional<Batch> wait(std::chrono::duration<Rep, Period> timeout) {
        gmmdet_verdict_view view{};
        const gmmdet_status s =
            detail::check(gmmdet_subscriber_wait(handle_, detail::to_ns(timeout, "wait"), &view),
                          "gmmdet_subscriber_wait");
        if (s == GMMDET_TIMEOUT) {
            return std::nullopt;
        }
        if (s == GMMDET_INTERRUPTED) {
            throw Interrupted();
        }
        return Batch(handle_, view);
    }

    /// What this subscriber has counted missing (docs/schema.md, "Counting what was lost").
    LossCounters counters() const {
        LossCounters c{};
        detail::check(gmmdet_subscriber_counters(handle_, &c), "gmmdet_subscriber_counters");
        return c;
    }

    /// Scorers publishing verdicts now.
    std::uint32_t scorers() const {
        std::uint32_t n = 0;
        detail::check(gmmdet_subscriber_scorers(handle_, &n), "gmmdet_subscriber_scorers");
        return n;
    }

    /// For an event loop: a descriptor readable while wake-ups are pending. When it is,
    /// clear_wakeups(), then wait(0ns) until std::nullopt (gmmdet.h, gmmdet_subscriber_fd).
    /// Owned by the subscriber: never close it.
    int fd() const {
        int fd = -1;
        detail::check(gmmdet_subscriber_fd(handle_, &fd), "gmmdet_subscriber_fd");
        return fd;
    }

    /// Takes the pending wake-ups: fd() is quiet until the next batch.
    void clear_wakeups() const {
        detail::check(gmmdet_subscriber_clear_wakeups(handle_), "gmmdet_subscriber_clear_wakeups");
    }

    /// Closes now (the destructor does it otherwise); no Batch of it may be used afterwards.
    void close() { detail::check(gmmdet_subscriber_close(&handle_), "gmmdet_subscriber_close"); }

    gmmdet_subscriber *raw() const noexcept { return handle_; }

private:
    void close_quietly() noexcept { (void)gmmdet_subscriber_close(&handle_); }

    gmmdet_subscriber *handle_ = nullptr;
};

// ---- In-process scorer ----------------------------------------------------------------------

/// Scores logits in this process with the kernel and policy of `gmmdet serve`.
class Scorer {
public:
    explicit Scorer(const std::string &model_path) {
        detail::require_compatible_library();
        detail::check(gmmdet_scorer_open(model_path.c_str(), &handle_), "gmmdet_scorer_open");
        detail::check(gmmdet_scorer_info(handle_, &info_), "gmmdet_scorer_info");
    }
    Scorer(const Scorer &) = delete;
    Scorer &operator=(const Scorer &) = delete;
    Scorer(Scorer &&other) noexcept
        : handle_(std::exchange(other.handle_, nullptr)), info_(other.info_) {}
    Scorer &operator=(Scorer &&other) noexcept {
        if (this != &other) {
            close_quietly();
            handle_ = std::exchange(other.handle_, nullptr);
            info_ = other.info_;
        }
        return *this;
    }
    ~Scorer() { close_quietly(); }

    /// D, head, classes, threshold, model_id.
    const ModelInfo &info() const noexcept { return info_; }

    /// Scores records.size() rows: `logits` must hold rows x info().logit_dim values,
    /// `per_class` nothing or rows x info().num_classes, `labels` nothing or one per row (the
    /// detector's predicted classes: echoed, and CLASS_DISAGREES where they differ).
    void score(Span<const float> logits, Span<Verdict> records, Span<float> per_class = {},
               Span<const std::uint32_t> labels = {}) {
        const std::size_t n = records.size();
        const std::size_t d = info_.logit_dim;
        if (logits.size() != n * d) {
            detail::fail(GMMDET_ERR_SIZE, "score: " + std::to_string(logits.size()) +
                                              " logits for " + std::to_string(n) +
                                              " records of D = " + std::to_string(d));
        }
        if (!labels.empty() && labels.size() != n) {
            detail::fail(GMMDET_ERR_SIZE, "score: " + std::to_string(labels.size()) +
                                              " labels for " + std::to_string(n) + " records");
        }
        detail::check(gmmdet_scorer_score(handle_, logits.data(), detail::to_count(n, "score"),
                                          info_.logit_dim, labels.empty() ? nullptr : labels.data(),
                                          records.data(), records.size(),
                                          per_class.empty() ? nullptr : per_class.data(),
                                          per_class.size()),
                      "gmmdet_scorer_score");
    }

    /// Closes now (the destructor does it otherwise).
    void close() { detail::check(gmmdet_scorer_close(&handle_), "gmmdet_scorer_close"); }

    gmmdet_scorer *raw() const noexcept { return handle_; }

private:
    void close_quietly() noexcept { (void)gmmdet_scorer_close(&handle_); }

    gmmdet_scorer *handle_ = nullptr;
    ModelInfo info_{};
};

// ---- Asking the scorer ----------------------------------------------------------------------

/// What the scorer of `service` serves (D, head, classes, threshold, model id), so a publisher
/// learns it without the model file; std::nullopt when no scorer answered within `timeout`.
/// It makes an iceoryx2 node for the question (milliseconds): ask once at start.
template <class Rep, class Period>
std::optional<ModelInfo> served_model(const std::string &service,
                                      std::chrono::duration<Rep, Period> timeout,
                                      const std::optional<Qos> &qos = std::nullopt) {
    detail::require_compatible_library();
    ModelInfo info{};
    const gmmdet_status s =
        detail::check(gmmdet_served_model(service.c_str(), qos ? &qos->raw : nullptr,
                                          detail::to_ns(timeout, "served_model"), &info),
                      "gmmdet_served_model");
    if (s != GMMDET_OK) {
        return std::nullopt;
    }
    return info;
}

} // namespace gmmdet

#endif // GMMDET_HPP
