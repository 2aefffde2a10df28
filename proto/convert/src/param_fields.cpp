#include "semmap/convert/param_fields.h"

namespace semmap::convert {

namespace {

// "UnknownSpace" -> "UNKNOWN_SPACE_": the prefix of an enum's value names (the style guide's
// spelling), which a parameter's choice leaves out.
std::string EnumValuePrefix(const std::string& enum_name) {
  std::string out;
  for (size_t i = 0; i < enum_name.size(); ++i) {
    const unsigned char c = static_cast<unsigned char>(enum_name[i]);
    if (std::isupper(c) && i > 0) out += '_';
    out += static_cast<char>(std::toupper(c));
  }
  return out + "_";
}

}  // namespace

bool ParamFieldValue(const google::protobuf::Message& msg,
                     const google::protobuf::FieldDescriptor* field, std::string* text,
                     double* number, bool* is_number) {
  using F = google::protobuf::FieldDescriptor;
  const google::protobuf::Reflection* r = msg.GetReflection();
  *is_number = true;
  switch (field->cpp_type()) {
    case F::CPPTYPE_DOUBLE:
      *number = r->GetDouble(msg, field);
      break;
    case F::CPPTYPE_FLOAT:
      *number = r->GetFloat(msg, field);
      break;
    case F::CPPTYPE_INT32:
      *number = r->GetInt32(msg, field);
      break;
    case F::CPPTYPE_UINT32:
      *number = r->GetUInt32(msg, field);
      break;
    case F::CPPTYPE_INT64:
      *number = static_cast<double>(r->GetInt64(msg, field));
      break;
    case F::CPPTYPE_UINT64:
      *number = static_cast<double>(r->GetUInt64(msg, field));
      break;
    case F::CPPTYPE_BOOL:
      *number = r->GetBool(msg, field) ? 1 : 0;
      break;
    case F::CPPTYPE_STRING:
      *is_number = false;
      *text = r->GetString(msg, field);
      return true;
    case F::CPPTYPE_ENUM: {
      *is_number = false;
      const google::protobuf::EnumValueDescriptor* v = r->GetEnum(msg, field);
      std::string name = v->name();
      const std::string prefix = EnumValuePrefix(field->enum_type()->name());
      if (name.rfind(prefix, 0) == 0) name = name.substr(prefix.size());
      for (char& c : name) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
      *text = name;
      return true;
    }
    default:
      return false;
  }
  *text = ShortestNumberText(*number);
  return true;
}

}  // namespace semmap::convert
