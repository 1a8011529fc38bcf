// wrapper_check: gmmdet.hpp's failure paths and ownership rules, against the real library
// (tests/c/cpp_clients.rs builds it through pkg-config, plainly and under ASan/UBSan). Needs no
// scorer running: SERVICE must be a service nobody serves; MODEL a model file.
//
// usage: wrapper_check SERVICE MODEL
#include <gmmdet/gmmdet.hpp>

#include <pthread.h>

#include <atomic>
#include <chrono>
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <string>
#include <thread>
#include <type_traits>
#include <vector>

namespace {

using namespace std::chrono_literals;

static_assert(!std::is_copy_constructible_v<gmmdet::Publisher>, "move-only");
static_assert(!std::is_copy_constructible_v<gmmdet::Subscriber>, "move-only");
static_assert(!std::is_copy_constructible_v<gmmdet::Scorer>, "move-only");
static_assert(!std::is_copy_constructible_v<gmmdet::Loan>, "move-only");
static_assert(!std::is_copy_constructible_v<gmmdet::Batch>, "move-only");
static_assert(std::is_nothrow_move_constructible_v<gmmdet::Loan>, "noexcept moves");
static_assert(std::is_nothrow_move_constructible_v<gmmdet::Batch>, "noexcept moves");
static_assert(!std::is_base_of_v<gmmdet::Error, gmmdet::Interrupted>,
              "catch (gmmdet::Error&) must not swallow an interruption");

int checks = 0;

[[noreturn]] void fail(const std::string &what) {
    std::fprintf(stderr, "wrapper_check: FAILED after %d checks: %s\n", checks, what.c_str());
    std::exit(1);
}

void expect(bool ok, const std::string &what) {
    if (!ok) {
        fail(what);
    }
    ++checks;
}

/// `f` must throw gmmdet::Error with `status` and a message naming `call`.
template <class F> void expect_error(gmmdet_status status, const char *call, F f) {
    try {
        f();
    } catch (const gmmdet::Error &e) {
        const std::string what = e.what();
        expect(e.status() == status, std::string(call) + ": status " + e.status_name() +
                                         ", expected " + gmmdet_status_name(status) + ": " + what);
        expect(what.find(call) != std::string::npos && what.size() > std::string(call).size() + 2,
               std::string("the message names ") + call + ": " + what);
        return;
    }
    fail(std::string(call) + ": no gmmdet::Error, expected " + gmmdet_status_name(status));
}

void scorer_checks(const std::string &model) {
    expect_error(GMMDET_ERR_MODEL, "gmmdet_scorer_open",
                 [&] { gmmdet::Scorer bad(model + ".missing"); });
    gmmdet::Scorer scorer(model);
    const gmmdet::ModelInfo info = scorer.info();
    expect(info.logit_dim > 0 && info.num_classes > 0, "model info");
    const std::size_t d = info.logit_dim, c = info.num_classes;
    std::vector<float> logits(3 * d, 0.5f), per_class(3 * c);
    std::vector<gmmdet::Verdict> records(3);
    std::vector<std::uint32_t> labels{0, 1, 2};
    scorer.score(logits, records, per_class, labels);
    expect(records[1].predicted_class == 1 && gmmdet::valid(records[1]), "a scored row");
    expect_error(GMMDET_ERR_SIZE, "score", [&] {
        scorer.score(gmmdet::Span<const float>(logits.data(), 3 * d - 1), records);
    });
    expect_error(GMMDET_ERR_SIZE, "score", [&] {
        scorer.score(logits, records, {}, gmmdet::Span<const std::uint32_t>(labels.data(), 2));
    });
    expect_error(GMMDET_ERR_SIZE, "gmmdet_scorer_score", [&] {
        scorer.score(logits, records, gmmdet::Span<float>(per_class.data(), 1));
    });
    scorer.score({}, gmmdet::Span<gmmdet::Verdict>());
    gmmdet::Scorer moved(std::move(scorer));
    expect(moved.info().model_id == info.model_id, "a moved scorer keeps its model");
    expect_error(GMMDET_ERR_NULL, "gmmdet_scorer_score", [&] { scorer.score(logits, records); });
}

void loan_checks(gmmdet::Publisher &p, std::size_t d) {
    expect_error(GMMDET_ERR_ARGUMENT, "loan", [&] { p.loan(GMMDET_MAX_DETECTIONS + 1); });
    {
        gmmdet::Loan a = p.loan(2), b = p.loan(0);
        expect(a.metas().size() == 2 && a.logits().rows() == 2 && a.logits().cols() == d,
               "a loan's views");
        expect(b.metas().empty() && b.logits().empty(), "an empty loan");
        expect_error(GMMDET_ERR_LIMIT, "gmmdet_publisher_loan", [&] { p.loan(1); });
    }
    // The two loans above were discarded by their destructors: two more fit.
    gmmdet::Loan a = p.loan(1), b = p.loan(1);
    for (float &x : a.logits().flat()) {
        x = 0.25f;
    }
    a.metas()[0] = gmmdet::DetectionMeta{0, 0, 1, 1, 0.5f, 0};
    p.send(std::move(a), 0, gmmdet::monotonic_ns());
    expect(!a, "a sent loan is empty");
    expect_error(GMMDET_ERR_HANDLE, "send", [&] { p.send(std::move(a), 1, 0); });
    gmmdet::Loan c = std::move(b);
    expect(!b && static_cast<bool>(c), "a moved loan");
    c.discard();
    c.discard(); // a second discard does nothing
    expect(!c, "a discarded loan is empty");
}

void publisher_checks(const std::string &service) {
    expect_error(GMMDET_ERR_ARGUMENT, "gmmdet_publisher_open",
                 [&] { gmmdet::Publisher p("", 1, 7, gmmdet::Head::softmax); });
    expect_error(GMMDET_ERR_ARGUMENT, "gmmdet_publisher_open",
                 [&] { gmmdet::Publisher p(service, 1, 7, static_cast<gmmdet::Head>(7)); });
    gmmdet::Publisher p(service, 1, 7, gmmdet::Head::softmax, gmmdet::Qos::defaults());
    expect(!p.wait_for_scorer(20ms) && p.scorers() == 0, "nobody serves " + service);
    expect_error(GMMDET_ERR_ARGUMENT, "wait_for_scorer", [&] { p.wait_for_scorer(-1ns); });
    expect(!gmmdet::served_model(service, 50ms), "no scorer says what it serves on " + service);
    expect_error(GMMDET_ERR_ARGUMENT, "served_model",
                 [&] { (void)gmmdet::served_model(service, -1ns); });
    expect_error(GMMDET_ERR_ARGUMENT, "gmmdet_served_model",
                 [&] { (void)gmmdet::served_model("", 1ms); });
    loan_checks(p, 7);
    std::vector<gmmdet::DetectionMeta> metas(2);
    std::vector<float> logits(2 * 7);
    expect_error(GMMDET_ERR_SIZE, "gmmdet_publisher_publish", [&] {
        p.publish(1, 0, metas, gmmdet::Span<const float>(logits.data(), 13));
    });
    p.publish(1, 0, metas, logits);
    {
        gmmdet::Publisher other(service, 2, 7, gmmdet::Head::softmax);
        gmmdet::Loan foreign = other.loan(1);
        expect_error(GMMDET_ERR_HANDLE, "send", [&] { p.send(std::move(foreign), 5, 0); });
        gmmdet::Loan x = other.loan(1), y = other.loan(1);
        expect(static_cast<bool>(x) && static_cast<bool>(y),
               "a loan refused by another publisher went back to its own");
    }
    gmmdet_status other = GMMDET_OK;
    std::thread([&] {
        try {
            (void)p.scorers();
        } catch (const gmmdet::Error &e) {
            other = e.status();
        }
    }).join();
    expect(other == GMMDET_ERR_THREAD, "a publisher used from another thread");
    gmmdet::Publisher q(std::move(p));
    expect(q.scorers() == 0, "a moved publisher works");
    expect_error(GMMDET_ERR_NULL, "gmmdet_publisher_scorers", [&] { (void)p.scorers(); });
    expect_error(GMMDET_ERR_NULL, "send", [&] { p.send(q.loan(1), 9, 0); });
    q.close();
    expect_error(GMMDET_ERR_NULL, "gmmdet_publisher_loan", [&] { q.loan(1); });
}

volatile std::sig_atomic_t usr1 = 0;
extern "C" void on_usr1(int) { usr1 = 1; }

/// A handled signal during a wait is gmmdet::Interrupted, not a timeout or an Error.
void interruption_check(gmmdet::Subscriber &s) {
    struct sigaction action {};
    action.sa_handler = on_usr1;
    sigemptyset(&action.sa_mask);
    sigaction(SIGUSR1, &action, nullptr);
    const pthread_t waiter = pthread_self();
    std::atomic<bool> done{false};
    std::thread signaller([&] {
        while (!done) {
            std::this_thread::sleep_for(50ms);
            pthread_kill(waiter, SIGUSR1);
        }
    });
    bool interrupted = false;
    try {
        // hours::max() saturates (no overflow into a negative or tiny timeout): only the
        // signal can end this wait.
        (void)s.wait(std::chrono::hours::max());
    } catch (const gmmdet::Interrupted &) {
        interrupted = true;
    }
    done = true;
    signaller.join();
    expect(interrupted && usr1 == 1, "a signal interrupts the wait");
}

void subscriber_checks(const std::string &service) {
    gmmdet::Subscriber s(service);
    expect(!s.wait(0ns).has_value() && !s.wait(10ms).has_value(), "nothing arrives");
    expect_error(GMMDET_ERR_ARGUMENT, "wait", [&] { (void)s.wait(-1ms); });
    expect_error(GMMDET_ERR_ARGUMENT, "wait", [&] {
        (void)s.wait(std::chrono::duration<double>(std::numeric_limits<double>::quiet_NaN()));
    });
    expect(!s.wait(std::chrono::duration<double, std::milli>(2.5)).has_value(),
           "a fractional timeout");
    const gmmdet::LossCounters c = s.counters();
    expect(c.lost_frames == 0 && c.lost_batches == 0 && s.scorers() == 0, "nothing counted");
    interruption_check(s);
    gmmdet::Subscriber t = std::move(s);
    expect_error(GMMDET_ERR_NULL, "gmmdet_subscriber_wait", [&] { (void)s.wait(0ns); });
    expect(!t.wait(0ns).has_value(), "a moved subscriber works");
    expect(t.fd() >= 0, "a subscriber has a descriptor");
    t.clear_wakeups();
    expect_error(GMMDET_ERR_NULL, "gmmdet_subscriber_fd", [&] { (void)s.fd(); });
    expect_error(GMMDET_ERR_NULL, "gmmdet_subscriber_clear_wakeups", [&] { s.clear_wakeups(); });
}

void span_checks() {
    std::vector<int> v{1, 2, 3};
    const gmmdet::Span<int> s = v;
    const gmmdet::Span<const int> c = s;
    expect(c.size() == 3 && c[2] == 3 && s.subspan(1, 2)[0] == 2, "span views");
    bool threw = false;
    try {
        (void)s.at(3);
    } catch (const std::out_of_range &) {
        threw = true;
    }
    expect(threw, "Span::at past the end throws");
    threw = false;
    try {
        (void)s.subspan(2, 2);
    } catch (const std::out_of_range &) {
        threw = true;
    }
    expect(threw, "Span::subspan past the end throws");
    const gmmdet::Rows<int> r(v.data(), 1, 3);
    expect(r.row(0).size() == 3 && r.flat().size() == 3, "rows views");
}

} // namespace

int main(int argc, char **argv) {
    if (argc != 3) {
        std::fprintf(stderr, "usage: wrapper_check SERVICE MODEL\n");
        return 2;
    }
    try {
        span_checks();
        scorer_checks(argv[2]);
        publisher_checks(argv[1]);
        subscriber_checks(argv[1]);
    } catch (const std::exception &e) {
        fail(std::string("unexpected exception: ") + e.what());
    }
    std::printf("wrapper_check: %d checks passed\n", checks);
    return 0;
}
