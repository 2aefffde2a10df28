// Request fields to declared parameters (params.h): the proto mapping of a ParamSet. A field of a
// request message with a parameter's name sets that parameter, range-checked by the declaration;
// a field with a deprecated name of it (a ParamAlias that applies to fields) sets it in the
// alias's unit. An enum field's values are spelled PREFIX_NAME (UNKNOWN_SPACE_FREE, MODE_FLYING)
// for the parameter's choice "name" (free, flying). Unset fields keep the target's value: for the
// fields without explicit presence (proto3 scalars and enums), 0 is unset.
#pragma once

#include <google/protobuf/descriptor.h>
#include <google/protobuf/message.h>

#include <cctype>
#include <string>

#include "semmap/mapstore/params.h"
#include "semmap/mapstore/status.h"

namespace semmap::convert {

/// The value of `field` of `msg` as text for `set` ("free" for UNKNOWN_SPACE_FREE) or as a number,
/// whichever the field holds; false for a field of another kind (messages, repeated fields).
bool ParamFieldValue(const google::protobuf::Message& msg,
                     const google::protobuf::FieldDescriptor* field, std::string* text,
                     double* number, bool* is_number);

/// Sets the parameters of `set` in `*out` from the fields of `msg` (see the file comment).
/// INVALID_ARGUMENT naming the field as the client spelt it and the parameter's range, or naming
/// both fields when a parameter and a deprecated name of it are both set.
template <class T>
Status ApplyParamFields(const google::protobuf::Message& msg, const ParamSet<T>& set, T* out) {
  const google::protobuf::Descriptor* d = msg.GetDescriptor();
  const google::protobuf::Reflection* r = msg.GetReflection();
  using Type = typename ParamSet<T>::Type;
  for (const auto& p : set.params()) {
    const google::protobuf::FieldDescriptor* own = d->FindFieldByName(p.name);
    const bool own_set = own != nullptr && !own->is_repeated() && r->HasField(msg, own);
    for (const ParamAlias& a : p.aliases) {
      if ((a.where & ParamAlias::kField) == 0) continue;
      const google::protobuf::FieldDescriptor* old = d->FindFieldByName(a.name);
      if (old == nullptr || old->is_repeated() || !r->HasField(msg, old)) continue;
      if (own_set) {
        return Status::InvalidArgument(a.name + " (deprecated) and " + p.name +
                                       " are both set; set " + p.name + " only");
      }
      std::string text;
      double number = 0;
      bool is_number = false;
      if (!ParamFieldValue(msg, old, &text, &number, &is_number)) continue;
      SEMMAP_RETURN_IF_ERROR(is_number && (p.type == Type::kInt || p.type == Type::kDouble)
                                 ? p.SetFromAlias(out, a, number)
                                 : ParamSet<T>::RenameParam(p.set(out, text), p.name, a.name));
    }
    if (!own_set) continue;
    std::string text;
    double number = 0;
    bool is_number = false;
    if (!ParamFieldValue(msg, own, &text, &number, &is_number)) continue;
    SEMMAP_RETURN_IF_ERROR(is_number && p.type != Type::kString && p.type != Type::kEnum
                               ? p.set_number(out, number)
                               : p.set(out, text));
  }
  return Status::Ok();
}

}  // namespace semmap::convert
