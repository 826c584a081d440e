// Runs one policy call on an engine session or a reference runner into freshly allocated outputs.
#pragma once

#include "runtime/call_io.h"
#include "wam/wam.hpp"

namespace wam::testing {

inline RunOptions fixed_budget(int budget) {
  RunOptions o;
  o.policy = {Policy::Kind::fixed, budget};
  return o;
}

template <class Runner>
CallOutputs run_call(Runner& runner, const CallInputs& inputs, const RunOptions& options) {
  CallOutputs out(runner.config());
  runner.run(input_views(inputs), out.view, options);
  return out;
}

}  // namespace wam::testing
