-- KEYS: expiring, then job:<id>, video:<id> for each id in ARGV[2..]. ARGV: now, ids.
-- Succeeded jobs past expires_at become 'expired' (their video key has timed out); returns how many.
local expired = 0
for i = 2, #ARGV do
  local id, job, video = ARGV[i], KEYS[2 * i - 2], KEYS[2 * i - 1]
  local due = redis.call('ZSCORE', KEYS[1], id)
  if due and tonumber(due) <= tonumber(ARGV[1]) then
    if redis.call('HGET', job, 'status') == 'succeeded' then redis.call('HSET', job, 'status', 'expired') end
    redis.call('DEL', video)
    redis.call('ZREM', KEYS[1], id)
    expired = expired + 1
  end
end
return expired
