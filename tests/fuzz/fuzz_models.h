// Tiny classifier models trained on the ground scene (fuzz_scenes.h), for the targets that need
// a model and for the corpus generator.
#pragma once

#include <string>

#include "fuzz_scenes.h"
#include "fuzz_util.h"
#include "semmap/classifier/pipeline.h"

namespace semmap::fuzz {

/// A model file of `backend` trained on two ground scenes, with the backend's parameters made
/// as small as they go (few trees, shallow, few iterations), as `semmap train` would write it.
inline std::string TinyModelBytes(const std::string& backend) {
  auto config = classifier::DefaultClassifierConfig(backend);
  Check(config.ok(), "a built-in backend has a default config");
  for (const auto& [name, value] : {std::pair<const char*, const char*>{"forest_trees", "2"},
                                    {"forest_depth", "3"},
                                    {"lbp_iterations", "2"},
                                    {"mean_field_iterations", "1"}}) {
    if (config->options.Has(name)) Check(config->options.Set(name, value).ok(), name);
  }
  config->threads = 1;
  config->features.threads = 1;
  auto schema = LabelSchema::Builtin("ground");
  auto c = classifier::Classifier::Create(*config, *schema);
  Check(c.ok(), "the tiny model's config is valid");
  Check(c->Train({GroundScene(240, 1), GroundScene(240, 2)}).ok(), "the tiny model trains");
  auto bytes = c->SaveToBytes();
  Check(bytes.ok(), "the tiny model saves");
  return *bytes;
}

}  // namespace semmap::fuzz
