-- KEYS: a stream. ARGV: group, min_idle_ms. Deletes the group's consumers that own no pending entry
-- and have not tried to read or claim for min_idle_ms (their workers stopped). Checked and deleted in
-- one script, so a consumer cannot receive an entry between the check and XGROUP DELCONSUMER (which
-- would drop that entry from the pending list). Returns the names deleted.
local deleted = {}
for _, consumer in ipairs(redis.call('XINFO', 'CONSUMERS', KEYS[1], ARGV[1])) do
  local c = {}
  for i = 1, #consumer, 2 do c[consumer[i]] = consumer[i + 1] end
  if tonumber(c['pending']) == 0 and tonumber(c['idle']) >= tonumber(ARGV[2]) then
    redis.call('XGROUP', 'DELCONSUMER', KEYS[1], ARGV[1], c['name'])
    table.insert(deleted, c['name'])
  end
end
return deleted
