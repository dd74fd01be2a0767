// plan_node.cpp: the HD-VPD planner from C++ (include/hdvpd.h + the static library),
// shaped like the core of a ROS 2 node: a class that owns the handles (RAII, freed in
// reverse order), turns status codes into exceptions carrying hdvpd_last_error(), and
// exposes one call a control loop makes per period — "here are the two newest camera
// frames and skeletons, and M candidate plans; which plan is best?".
//
// It encodes two synthetic RGB-D frame pairs (hdvpd_synthetic_view, as a camera driver
// would deliver them), evaluates M synthetic candidate plans of H steps with a push
// cost on the particles near the box (hdvpd_planner_encode + hdvpd_planner_evaluate)
// a few times, and prints the ranking, the latency of each evaluation and, as its last
// line, one JSON object. It also shows that bad input is an exception, not a crash:
// an evaluation with a wrong buffer length is refused with the library's message.
//
// Args: [--weights PATH] [--candidates M] [--horizon H] [--deadline-ms D]
//       [--repeats R] [--threads T]
// Build and run: bash examples/c/run.sh builds it beside control_loop.c and runs it
// with `--cpp` (CI does); by hand:
//   c++ -std=c++17 -O2 -Iinclude examples/c/plan_node.cpp
//       target/release/libhdvpd_capi.a -lpthread -ldl -lm -o plan_node
#include <algorithm>
#include <array>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <stdexcept>
#include <string>
#include <vector>

#include "hdvpd.h"

namespace hdvpd {

// A failed call: the status and the library's message for it.
struct Error : std::runtime_error {
    HdvpdStatus status;
    Error(const char *what, HdvpdStatus s)
        : std::runtime_error(std::string(what) + ": " + hdvpd_last_error()), status(s) {}
};

inline void check(HdvpdStatus s, const char *what) {
    if (s != HDVPD_STATUS_OK) throw Error(what, s);
}

constexpr size_t kSkeletonFloats = HDVPD_SKELETON_POINTS * 3;

// One camera's newest frame, in the buffers a driver fills.
struct Frame {
    HdvpdCamera camera{};
    std::vector<uint8_t> rgb;
    std::vector<float> depth_m;

    HdvpdObservation observation() const {
        HdvpdObservation o{};
        o.camera = camera;
        o.rgb = rgb.data();
        o.rgb_len = rgb.size();
        o.depth_m = depth_m.data();
        o.depth_mm = nullptr;
        o.depth_len = depth_m.size();
        return o;
    }
};

// What one evaluation returns.
struct PlanResult {
    std::vector<float> costs;      // per candidate (NaN where not evaluated)
    std::vector<uint32_t> ranking; // best first
    HdvpdPlanSummary summary{};
};

// Weights, encoder and planner for one camera rig and particle count. Every buffer is
// allocated here; plan() allocates nothing in the library (its own vectors are sized
// here too).
class WorldModel {
  public:
    WorldModel(const char *weights_path, size_t height, size_t width, size_t cameras,
               size_t max_candidates, size_t max_horizon, size_t threads) {
        check(hdvpd_weights_load(weights_path, &weights_), "hdvpd_weights_load");
        check(hdvpd_weights_info(weights_, &info_), "hdvpd_weights_info");
        check(hdvpd_encoder_create(weights_, height, width, cameras, info_.particles, threads,
                                   HDVPD_PRECISION_F32, &encoder_),
              "hdvpd_encoder_create");
        check(hdvpd_planner_create(weights_, info_.particles, max_candidates, max_horizon,
                                   threads, HDVPD_PRECISION_F32, &planner_),
              "hdvpd_planner_create");
        result_.costs.resize(max_candidates);
        result_.ranking.resize(max_candidates);
        prev_.reserve(cameras);
        last_.reserve(cameras);
    }
    ~WorldModel() {
        hdvpd_planner_free(planner_);
        hdvpd_encoder_free(encoder_);
        hdvpd_weights_free(weights_);
    }
    WorldModel(const WorldModel &) = delete;
    WorldModel &operator=(const WorldModel &) = delete;

    size_t particles() const { return info_.particles; }

    // Encodes the two newest frame sets (T−2, T−1; skeletons: 2 × 78 floats) and ranks
    // `candidates` plans of `horizon` skeletons each (candidate-major) by `cost`.
    // `plans_len` is the plans buffer's length (the library checks it).
    const PlanResult &plan(const std::vector<Frame> &prev, const std::vector<Frame> &last,
                           const float *skeletons, const float *plans, size_t plans_len,
                           size_t candidates, size_t horizon, const HdvpdPlanCost &cost,
                           uint64_t seed, double deadline_ms) {
        prev_.clear();
        last_.clear();
        for (const Frame &f : prev) prev_.push_back(f.observation());
        for (const Frame &f : last) last_.push_back(f.observation());
        check(hdvpd_planner_encode(planner_, encoder_, prev_.data(), prev_.size(), last_.data(),
                                   last_.size(), seed, skeletons, 2 * kSkeletonFloats),
              "hdvpd_planner_encode");
        check(hdvpd_planner_evaluate(planner_, plans, plans_len, candidates, horizon, &cost,
                                     seed, deadline_ms, result_.costs.data(), candidates,
                                     result_.ranking.data(), candidates, &result_.summary),
              "hdvpd_planner_evaluate");
        return result_;
    }

  private:
    HdvpdWeights *weights_ = nullptr;
    HdvpdEncoder *encoder_ = nullptr;
    HdvpdPlanner *planner_ = nullptr;
    HdvpdModelInfo info_{};
    PlanResult result_;
    std::vector<HdvpdObservation> prev_, last_;
};

} // namespace hdvpd

int main(int argc, char **argv) {
    const char *weights = "weights/mujoco-small-interlacer.safetensors";
    size_t candidates = 8, horizon = 3, repeats = 3, threads = 2;
    double deadline_ms = -1.0;
    for (int i = 1; i < argc; i++) {
        std::string a = argv[i];
        auto value = [&]() -> const char * {
            if (i + 1 >= argc) {
                std::fprintf(stderr, "plan_node: %s needs a value\n", a.c_str());
                std::exit(2);
            }
            return argv[++i];
        };
        auto count = [&](size_t lo, size_t hi) {
            const char *v = value();
            char *end = nullptr;
            unsigned long long n = std::strtoull(v, &end, 10);
            if (*v == '\0' || *end != '\0' || n < lo || n > hi) {
                std::fprintf(stderr, "plan_node: %s %s: expected %zu..%zu\n", a.c_str(), v, lo, hi);
                std::exit(2);
            }
            return static_cast<size_t>(n);
        };
        if (a == "--weights") weights = value();
        else if (a == "--candidates") candidates = count(1, 256);
        else if (a == "--horizon") horizon = count(1, 16);
        else if (a == "--repeats") repeats = count(1, 10000);
        else if (a == "--threads") threads = count(1, 64);
        else if (a == "--deadline-ms") deadline_ms = std::atof(value());
        else {
            std::fprintf(stderr, "plan_node: unknown argument %s\n", a.c_str());
            return 2;
        }
    }
    const size_t height = 120, width = 160, cameras = 2;
    try {
        hdvpd::WorldModel model(weights, height, width, cameras, candidates, horizon, threads);

        // Two frame sets from the synthetic rig (a driver would fill these buffers).
        std::vector<hdvpd::Frame> frames(cameras);
        for (size_t c = 0; c < cameras; c++) {
            hdvpd::Frame &f = frames[c];
            f.rgb.resize(height * width * 3);
            f.depth_m.resize(height * width);
            hdvpd::check(hdvpd_synthetic_view(c, height, width, &f.camera, f.rgb.data(),
                                              f.rgb.size(), f.depth_m.data(), f.depth_m.size()),
                         "hdvpd_synthetic_view");
        }
        std::vector<float> skeletons(2 * hdvpd::kSkeletonFloats);
        hdvpd::check(hdvpd_synthetic_skeletons(1, skeletons.data(), skeletons.size()),
                     "hdvpd_synthetic_skeletons");
        std::vector<float> plans(candidates * horizon * hdvpd::kSkeletonFloats);
        hdvpd::check(hdvpd_synthetic_skeletons(2, plans.data(), plans.size()),
                     "hdvpd_synthetic_skeletons");
        // Push the box of the synthetic scene (x, y in [0.4, 0.6] m, 12 cm tall; the
        // region leaves out the table top) 5 cm along +y.
        HdvpdPlanCost cost{};
        cost.kind = HDVPD_COST_KIND_PUSH;
        cost.region.kind = HDVPD_REGION_KIND_BOX;
        const float lo[3] = {0.38f, 0.38f, 0.02f}, hi[3] = {0.62f, 0.62f, 0.15f};
        std::copy(lo, lo + 3, cost.region.min);
        std::copy(hi, hi + 3, cost.region.max);
        cost.axis[1] = 1.0f;
        cost.goal = 0.05f;

        std::vector<double> ms;
        const hdvpd::PlanResult *r = nullptr;
        for (size_t k = 0; k < repeats; k++) {
            auto t0 = std::chrono::steady_clock::now();
            r = &model.plan(frames, frames, skeletons.data(), plans.data(), plans.size(),
                            candidates, horizon, cost, 7, deadline_ms);
            ms.push_back(std::chrono::duration<double, std::milli>(
                             std::chrono::steady_clock::now() - t0)
                             .count());
        }
        std::printf("rank  candidate  predicted cost (m)\n");
        for (size_t i = 0; i < r->summary.evaluated; i++)
            std::printf("%4zu  %9u  %.4f\n", i, r->ranking[i], r->costs[r->ranking[i]]);

        // Bad input is an error with a message, not a crash.
        std::string refused;
        try {
            model.plan(frames, frames, skeletons.data(), plans.data(), plans.size() - 1,
                       candidates, horizon, cost, 7, deadline_ms);
        } catch (const hdvpd::Error &e) {
            refused = e.what();
        }
        if (refused.empty()) {
            std::fprintf(stderr, "plan_node: a short plans buffer was accepted\n");
            return 1;
        }
        std::printf("refused as expected: %s\n", refused.c_str());

        std::vector<double> sorted = ms;
        std::sort(sorted.begin(), sorted.end());
        std::printf("{\"particles\": %zu, \"candidates\": %zu, \"horizon\": %zu, \"evaluated\": %zu, "
                    "\"selected\": %zu, \"best\": %u, \"p50_ms\": %.1f, \"max_ms\": %.1f, "
                    "\"bad_input_refused\": true}\n",
                    model.particles(), candidates, horizon, r->summary.evaluated,
                    r->summary.selected, r->ranking[0], sorted[sorted.size() / 2], sorted.back());
    } catch (const hdvpd::Error &e) {
        std::fprintf(stderr, "plan_node: %s\n", e.what());
        return 1;
    }
    return 0;
}
