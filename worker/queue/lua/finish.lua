-- KEYS: the six job keys. ARGV: id, token, now, expires_at, record_ttl_s, status, code, message,
-- max_attempts, retry ('1' or '0'), idle_ms. A retried job goes back to 'queued' and stays pending
-- in its stream, made idle past the lease so that the next claim reclaims it.
local id = ARGV[1]
if not holds(ARGV[2]) then return 0 end
local attempts = tonumber(redis.call('HGET', JOB, 'attempts'))
if ARGV[10] == '1' and attempts < tonumber(ARGV[9]) then
  transition(id, 'queued')
  redis.call('HSET', JOB, 'error_message', ARGV[8], 'progress_step', 0)
  redis.call('HDEL', JOB, 'lease_token')
  local s = redis.call('HMGET', JOB, 'entry_id', 'worker_id')
  redis.call('XCLAIM', STREAM, 'workers', s[2], 0, s[1], 'IDLE', ARGV[11], 'JUSTID')
  return 1
end
finish(id, ARGV[6], ARGV[3], ARGV[4], ARGV[5], ARGV[7], ARGV[8])
return 1
