// subscriber: prints every verdict batch from NAME/verdicts, one line per record, then the loss
// counters. Floats are printed with %.9g, which round-trips every float32 exactly (nan, inf and
// -inf as such), so a test can compare them bit for bit. Lines:
//   subscribed: NAME/verdicts                      once open (a batch sent from now on arrives)
//   batch DETECTOR FRAME N CLASSES BATCH_FLAGS REJECTED INVALID SEQUENCE MODEL_ID(hex)
//   record FRAME I MAX_LOG_LIKELIHOOD BEST_CLASS PREDICTED_CLASS FLAGS
//   per_class FRAME I V1 ... VC                    only when the scorer sends per-class values
//   counters LOST_FRAMES LOST_BATCHES SCORER_RESTARTS DETECTOR_RESTARTS REJECTED_BATCHES
// It stops after --frames N batches (0: no limit), after --timeout seconds in all, or on
// SIGINT/SIGTERM; exit status 1 when N batches were asked for and fewer came.
//
// usage: subscriber [--service NAME] [--frames N] [--timeout SECS]
#include <gmmdet/gmmdet.hpp>

#include <algorithm>
#include <chrono>
#include <csignal>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <stdexcept>
#include <string>

namespace {

volatile std::sig_atomic_t stop_requested = 0;

extern "C" void on_stop_signal(int) { stop_requested = 1; }

/// SIGINT and SIGTERM set a flag, without SA_RESTART: the wait returns GMMDET_INTERRUPTED
/// (gmmdet::Interrupted) and the loop looks at the flag.
void install_stop_handler() {
    struct sigaction action {};
    action.sa_handler = on_stop_signal;
    sigemptyset(&action.sa_mask);
    sigaction(SIGINT, &action, nullptr);
    sigaction(SIGTERM, &action, nullptr);
}

struct Options {
    std::string service = "gmmdet";
    unsigned long long frames = 0;
    double timeout = 10.0;
};

Options parse_options(int argc, char **argv) {
    Options o;
    for (int i = 1; i < argc; i += 2) {
        const std::string flag = argv[i];
        if (i + 1 >= argc) {
            throw std::invalid_argument(flag + " needs a value");
        }
        const std::string value = argv[i + 1];
        char *end = nullptr;
        if (flag == "--service") {
            o.service = value;
        } else if (flag == "--frames") {
            o.frames = std::strtoull(value.c_str(), &end, 10);
            if (value.empty() || value[0] == '-' || *end != '\0') {
                throw std::invalid_argument("--frames: '" + value + "' is not a count");
            }
        } else if (flag == "--timeout") {
            o.timeout = std::strtod(value.c_str(), &end);
            if (value.empty() || *end != '\0' || !(o.timeout > 0.0) || o.timeout > 1e6) {
                throw std::invalid_argument("--timeout: '" + value + "' is not in (0, 1e6] s");
            }
        } else {
            throw std::invalid_argument("unknown flag '" + flag + "'");
        }
    }
    return o;
}

void print_batch(const gmmdet::Batch &batch) {
    const gmmdet::VerdictBatchHeader &h = batch.header();
    std::printf("batch %llu %llu %zu %zu %u %u %u %llu %016llx\n",
                static_cast<unsigned long long>(h.detector_id),
                static_cast<unsigned long long>(h.frame_id), batch.size(), batch.num_classes(),
                h.batch_flags, h.num_rejected, h.num_invalid,
                static_cast<unsigned long long>(h.sequence),
                static_cast<unsigned long long>(h.model_id));
    const auto frame = static_cast<unsigned long long>(h.frame_id);
    const gmmdet::Span<const gmmdet::Verdict> records = batch.records();
    for (std::size_t i = 0; i < records.size(); ++i) {
        const gmmdet::Verdict &v = records[i];
        std::printf("record %llu %zu %.9g %u %u %u\n", frame, i,
                    static_cast<double>(v.max_log_likelihood), v.best_class, v.predicted_class,
                    v.flags);
    }
    const gmmdet::Rows<const float> per_class = batch.per_class();
    for (std::size_t i = 0; !per_class.empty() && i < per_class.rows(); ++i) {
        std::printf("per_class %llu %zu", frame, i);
        for (const float x : per_class[i]) {
            std::printf(" %.9g", static_cast<double>(x));
        }
        std::printf("\n");
    }
}

void print_counters(const gmmdet::LossCounters &c) {
    std::printf("counters %llu %llu %llu %llu %llu\n",
                static_cast<unsigned long long>(c.lost_frames),
                static_cast<unsigned long long>(c.lost_batches),
                static_cast<unsigned long long>(c.scorer_restarts),
                static_cast<unsigned long long>(c.detector_restarts),
                static_cast<unsigned long long>(c.rejected_batches));
}

int run(const Options &o) {
    using clock = std::chrono::steady_clock;
    gmmdet::Subscriber subscriber(o.service);
    std::printf("subscribed: %s/verdicts\n", o.service.c_str());
    std::fflush(stdout);
    const auto deadline = clock::now() + std::chrono::duration_cast<clock::duration>(
                                             std::chrono::duration<double>(o.timeout));
    unsigned long long received = 0;
    while (!stop_requested && (o.frames == 0 || received < o.frames) && clock::now() < deadline) {
        const auto left = std::chrono::duration_cast<std::chrono::nanoseconds>(deadline - clock::now());
        try {
            if (auto batch = subscriber.wait(std::min(left, std::chrono::nanoseconds(100000000)))) {
                print_batch(*batch);
                ++received;
            }
        } catch (const gmmdet::Interrupted &) {
            // A signal we handle: the loop condition looks at the flag.
        }
    }
    print_counters(subscriber.counters());
    std::fflush(stdout);
    if (o.frames != 0 && received < o.frames && !stop_requested) {
        std::fprintf(stderr, "subscriber: %llu of %llu batches within %g s\n", received, o.frames,
                     o.timeout);
        return 1;
    }
    return 0;
}

} // namespace

int main(int argc, char **argv) {
    install_stop_handler();
    try {
        return run(parse_options(argc, argv));
    } catch (const std::invalid_argument &e) {
        std::fprintf(stderr,
                     "subscriber: %s\nusage: subscriber [--service NAME] [--frames N] "
                     "[--timeout SECS]\n",
                     e.what());
        return 2;
    } catch (const std::exception &e) {
        std::fprintf(stderr, "subscriber: %s\n", e.what());
        return 1;
    }
}
